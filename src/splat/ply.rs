//! The standard 3DGS PLY layout (binary little-endian): `x y z nx ny nz f_dc_0..2 opacity
//! scale_0..2 rot_0..3`, with `RGB = 0.5 + C0·f_dc`, opacity as a logit, log-scales, and the
//! rotation as (w, x, y, z). SuperSplat, Brush and gsplat's viewers open it.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::Path;

use super::map::Gaussian;

/// Zeroth-order spherical-harmonic constant, 1 / (2√π).
pub const SH_C0: f32 = 0.282_094_8;

const PROPERTIES: [&str; 17] = [
    "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
    "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
];

#[derive(Debug, thiserror::Error)]
pub enum PlyError {
    #[error("PLY i/o: {0}")]
    Io(#[from] std::io::Error),
    #[error("not a 3DGS PLY: {0}")]
    Format(String),
}

pub fn write_ply(mut out: impl Write, gaussians: &[Gaussian]) -> Result<(), PlyError> {
    let mut header = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\n",
        gaussians.len()
    );
    for p in PROPERTIES {
        header.push_str(&format!("property float {p}\n"));
    }
    header.push_str("end_header\n");
    out.write_all(header.as_bytes())?;
    let mut buf = Vec::with_capacity(gaussians.len() * PROPERTIES.len() * 4);
    for g in gaussians {
        let [qx, qy, qz, qw] = g.rotation;
        let row = [
            g.mean[0],
            g.mean[1],
            g.mean[2],
            0.0,
            0.0,
            0.0,
            (g.color[0] - 0.5) / SH_C0,
            (g.color[1] - 0.5) / SH_C0,
            (g.color[2] - 0.5) / SH_C0,
            g.opacity_logit,
            g.log_scale[0],
            g.log_scale[1],
            g.log_scale[2],
            qw,
            qx,
            qy,
            qz,
        ];
        for v in row {
            buf.extend_from_slice(&v.to_le_bytes());
        }
    }
    out.write_all(&buf)?;
    Ok(())
}

pub fn save_ply(path: &Path, gaussians: &[Gaussian]) -> Result<(), PlyError> {
    let file = std::fs::File::create(path)?;
    let mut w = std::io::BufWriter::new(file);
    write_ply(&mut w, gaussians)?;
    w.flush()?;
    Ok(())
}

/// Reads a binary little-endian 3DGS PLY with float properties (extra properties such as
/// `f_rest_*` are skipped).
pub fn read_ply(input: impl Read) -> Result<Vec<Gaussian>, PlyError> {
    let mut r = BufReader::new(input);
    let mut line = String::new();
    let mut count = None;
    let mut props: Vec<String> = Vec::new();
    let mut in_vertex = false;
    r.read_line(&mut line)?;
    if line.trim() != "ply" {
        return Err(PlyError::Format("missing 'ply' magic".into()));
    }
    loop {
        line.clear();
        if r.read_line(&mut line)? == 0 {
            return Err(PlyError::Format("header ends early".into()));
        }
        let t: Vec<&str> = line.split_whitespace().collect();
        match t.as_slice() {
            ["end_header"] => break,
            ["format", f, _] if *f != "binary_little_endian" => {
                return Err(PlyError::Format(format!("format {f} is not supported")))
            }
            ["element", "vertex", n] => {
                if count.is_some() {
                    return Err(PlyError::Format("two vertex elements".into()));
                }
                in_vertex = true;
                count = Some(
                    n.parse::<usize>()
                        .map_err(|_| PlyError::Format(format!("bad vertex count {n}")))?,
                )
            }
            ["element", name, _] => {
                // Data of an element before the vertices would shift where they start.
                if count.is_none() {
                    return Err(PlyError::Format(format!(
                        "element {name} before vertex is not supported"
                    )));
                }
                in_vertex = false;
            }
            ["property", ty, name] if in_vertex => {
                if *ty != "float" {
                    return Err(PlyError::Format(format!(
                        "property {name} is {ty}, expected float"
                    )));
                }
                props.push(name.to_string());
            }
            _ => {}
        }
    }
    let count = count.ok_or_else(|| PlyError::Format("no vertex element".into()))?;
    let idx = |name: &str| {
        props
            .iter()
            .position(|p| p == name)
            .ok_or_else(|| PlyError::Format(format!("missing property {name}")))
    };
    let cols: Vec<usize> = PROPERTIES
        .iter()
        .filter(|p| !p.starts_with('n'))
        .map(|p| idx(p))
        .collect::<Result<_, _>>()?;
    let stride = props.len();
    // Read what the file holds rather than trusting the header's count for the allocation.
    let bytes = count
        .checked_mul(stride * 4)
        .ok_or_else(|| PlyError::Format(format!("vertex count {count} is too large")))?;
    let mut data = Vec::new();
    r.take(bytes as u64).read_to_end(&mut data)?;
    if data.len() != bytes {
        return Err(PlyError::Format(format!(
            "header promises {count} vertices ({bytes} bytes), file has {} bytes",
            data.len()
        )));
    }
    let f = |row: usize, col: usize| {
        let o = (row * stride + col) * 4;
        f32::from_le_bytes([data[o], data[o + 1], data[o + 2], data[o + 3]])
    };
    Ok((0..count)
        .map(|i| {
            let v: Vec<f32> = cols.iter().map(|&c| f(i, c)).collect();
            // v: x y z f_dc0..2 opacity scale0..2 rot0..3
            Gaussian {
                mean: [v[0], v[1], v[2]],
                color: [0.5 + SH_C0 * v[3], 0.5 + SH_C0 * v[4], 0.5 + SH_C0 * v[5]],
                opacity_logit: v[6],
                log_scale: [v[7], v[8], v[9]],
                rotation: [v[11], v[12], v[13], v[10]],
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_layout() {
        let g = vec![
            Gaussian {
                mean: [1.0, 2.0, 3.0],
                log_scale: [-1.0, -2.0, -3.0],
                rotation: [0.1, 0.2, 0.3, 0.9],
                color: [0.2, 0.5, 0.8],
                opacity_logit: 1.5,
            };
            3
        ];
        let mut bytes = Vec::new();
        write_ply(&mut bytes, &g).unwrap();
        let text = String::from_utf8_lossy(&bytes);
        assert!(text.contains("element vertex 3\n") && text.contains("property float rot_3\n"));
        let back = read_ply(&bytes[..]).unwrap();
        assert_eq!(back.len(), 3);
        for (a, b) in back.iter().zip(&g) {
            for k in 0..3 {
                assert!((a.color[k] - b.color[k]).abs() < 1e-6);
            }
            assert_eq!(a.rotation, b.rotation);
            assert_eq!(a.mean, b.mean);
        }
        // rot_0 is w: the first rotation float after scale_2.
        let header_len = text.find("end_header\n").unwrap() + "end_header\n".len();
        let w = f32::from_le_bytes(
            bytes[header_len + 13 * 4..header_len + 14 * 4]
                .try_into()
                .unwrap(),
        );
        assert_eq!(w, 0.9);
        assert!(read_ply(&b"nope"[..]).is_err());
        // A header promising more vertices than the file holds is an error, not a panic.
        let truncated = &bytes[..bytes.len() - 5];
        assert!(read_ply(truncated)
            .unwrap_err()
            .to_string()
            .contains("promises 3 vertices"));
        let huge = String::from_utf8_lossy(&bytes[..header_len])
            .replace("vertex 3", "vertex 99999999999999999");
        assert!(read_ply(huge.as_bytes()).is_err());
    }
}
