//! Helpers shared by the readers: natural ordering, folder listings, timestamp association.

use std::cmp::Ordering;
use std::path::{Path, PathBuf};

use super::DatasetError;

/// Colour image extensions the readers pick up (lower case).
pub(crate) const IMAGE_EXTENSIONS: [&str; 4] = ["png", "jpg", "jpeg", "ppm"];

/// Numeric-aware string order: runs of ASCII digits compare by value, so `2.png < 10.png`;
/// everything else compares bytewise. Equal values with different zero padding fall back to
/// plain string order, so the result is a total order consistent with equality.
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    let (x, y) = (a.as_bytes(), b.as_bytes());
    let (mut i, mut j) = (0, 0);
    while i < x.len() && j < y.len() {
        if x[i].is_ascii_digit() && y[j].is_ascii_digit() {
            let si = i;
            while i < x.len() && x[i].is_ascii_digit() {
                i += 1;
            }
            let sj = j;
            while j < y.len() && y[j].is_ascii_digit() {
                j += 1;
            }
            let strip = |s: &[u8]| {
                let nz = s.iter().position(|&c| c != b'0').unwrap_or(s.len());
                s[nz..].to_vec()
            };
            let (na, nb) = (strip(&x[si..i]), strip(&y[sj..j]));
            let ord = na.len().cmp(&nb.len()).then_with(|| na.cmp(&nb));
            if ord != Ordering::Equal {
                return ord;
            }
        } else {
            let ord = x[i].cmp(&y[j]);
            if ord != Ordering::Equal {
                return ord;
            }
            i += 1;
            j += 1;
        }
    }
    (x.len() - i).cmp(&(y.len() - j)).then_with(|| a.cmp(b))
}

/// Sorts paths naturally by file name.
pub(crate) fn sort_natural(paths: &mut [PathBuf]) {
    paths.sort_by(|a, b| natural_cmp(&file_name(a), &file_name(b)));
}

pub(crate) fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

pub(crate) fn has_extension(p: &Path, exts: &[&str]) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| exts.iter().any(|x| e.eq_ignore_ascii_case(x)))
}

/// Regular files directly in `dir` (unsorted).
pub(crate) fn list_files(dir: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    let rd = std::fs::read_dir(dir).map_err(|e| DatasetError::io(dir, e))?;
    let mut out = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| DatasetError::io(dir, e))?;
        let p = entry.path();
        if p.is_file() {
            out.push(p);
        }
    }
    Ok(out)
}

/// Files in `dir` with one of `exts`, in natural order of their names.
pub(crate) fn list_with_extensions(
    dir: &Path,
    exts: &[&str],
) -> Result<Vec<PathBuf>, DatasetError> {
    let mut files: Vec<PathBuf> = list_files(dir)?
        .into_iter()
        .filter(|p| has_extension(p, exts))
        .collect();
    sort_natural(&mut files);
    Ok(files)
}

/// Colour images directly in `dir`, in natural order.
pub(crate) fn list_images(dir: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    list_with_extensions(dir, &IMAGE_EXTENSIONS)
}

pub(crate) fn read_text(path: &Path) -> Result<String, DatasetError> {
    std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))
}

/// The whitespace/comma separated numbers on a line, or `None` for blank and `#` lines.
pub(crate) fn numbers(line: &str) -> Option<Result<Vec<f64>, String>> {
    let line = line.trim();
    if line.is_empty() || line.starts_with('#') {
        return None;
    }
    Some(
        line.split(|c: char| c.is_whitespace() || c == ',')
            .filter(|s| !s.is_empty())
            .map(|s| match s.parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(v),
                _ => Err(format!("'{s}' is not a finite number")),
            })
            .collect(),
    )
}

/// Timestamps sorted once for nearest-neighbour look-ups.
pub(crate) struct TimeIndex {
    sorted: Vec<(f64, usize)>,
}

impl TimeIndex {
    pub(crate) fn new(times: &[f64]) -> Self {
        let mut sorted: Vec<(f64, usize)> = times
            .iter()
            .copied()
            .enumerate()
            .map(|(i, t)| (t, i))
            .collect();
        sorted.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        Self { sorted }
    }

    /// Index (into the original slice) of the time nearest to `t`, if within `tol`. Ties go to
    /// the earlier time.
    pub(crate) fn nearest(&self, t: f64, tol: f64) -> Option<usize> {
        let k = self.sorted.partition_point(|&(s, _)| s < t);
        let mut best: Option<(f64, usize)> = None;
        for c in [k.wrapping_sub(1), k] {
            if let Some(&(s, i)) = self.sorted.get(c) {
                let d = (s - t).abs();
                if best.is_none_or(|(bd, _)| d < bd) {
                    best = Some((d, i));
                }
            }
        }
        best.filter(|&(d, _)| d <= tol).map(|(_, i)| i)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_order() {
        let mut v = vec![
            "10.png",
            "2.png",
            "1.png",
            "frame_100.jpg",
            "frame_20.jpg",
            "a.png",
            "001.png",
            "B.png",
        ];
        v.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(
            v,
            vec![
                "001.png",
                "1.png",
                "2.png",
                "10.png",
                "B.png",
                "a.png",
                "frame_20.jpg",
                "frame_100.jpg"
            ]
        );
        assert_eq!(natural_cmp("x", "x"), Ordering::Equal);
        assert_eq!(natural_cmp("x1", "x"), Ordering::Greater);
        assert_eq!(natural_cmp("img9b", "img9a"), Ordering::Greater);
        assert_eq!(
            natural_cmp("99999999999999999999999", "100000000000000000000000"),
            Ordering::Less
        );
    }

    #[test]
    fn nearest_within_tolerance() {
        let idx = TimeIndex::new(&[3.0, 1.0, 2.0, 2.5]);
        assert_eq!(idx.nearest(1.01, 0.02), Some(1));
        assert_eq!(idx.nearest(2.3, 0.5), Some(3));
        assert_eq!(idx.nearest(2.2, 0.5), Some(2));
        assert_eq!(idx.nearest(1.5, 0.02), None);
        assert_eq!(idx.nearest(10.0, 0.02), None);
        assert_eq!(idx.nearest(-10.0, 20.0), Some(1));
        assert_eq!(TimeIndex::new(&[]).nearest(0.0, 1.0), None);
    }

    #[test]
    fn numbers_skip_comments() {
        assert!(numbers("  # c").is_none());
        assert!(numbers("   ").is_none());
        assert_eq!(numbers("1, 2 3").unwrap().unwrap(), vec![1.0, 2.0, 3.0]);
        assert!(numbers("1 nan").unwrap().is_err());
        assert!(numbers("timestamp filename").unwrap().is_err());
    }
}
