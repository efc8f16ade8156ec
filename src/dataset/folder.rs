//! A plain folder of images (`.png`, `.jpg`, `.jpeg`, `.ppm`) in natural order of their names;
//! the timestamp is the index. No depth, poses or intrinsics.

use std::path::Path;

use super::util::list_images;
use super::{DatasetError, DatasetKind, FrameEntry, SequenceDataset};

pub(crate) fn read(root: &Path) -> Result<SequenceDataset, DatasetError> {
    let images = list_images(root)?;
    if images.is_empty() {
        return Err(DatasetError::Empty {
            path: root.to_owned(),
            why: "no .png, .jpg, .jpeg or .ppm images".into(),
        });
    }
    let entries = images
        .into_iter()
        .enumerate()
        .map(|(i, rgb)| FrameEntry {
            timestamp: i as f64,
            rgb,
            depth: None,
            pose_cw: None,
        })
        .collect();
    Ok(SequenceDataset::new(
        DatasetKind::ImageFolder,
        root.to_owned(),
        entries,
        1.0,
        None,
        false,
    ))
}

#[cfg(test)]
mod tests {
    use super::super::test_util::*;
    use super::super::{open, OpenOptions};
    use super::*;

    #[test]
    fn natural_order_and_extensions() {
        let dir = tempfile::tempdir().unwrap();
        for (i, name) in ["10.png", "2.jpg", "1.PPM", "3.jpeg"].iter().enumerate() {
            write_rgb(&dir.path().join(name), 5, 4, i as u8);
        }
        write(&dir.path().join("notes.txt"), "x");
        write(&dir.path().join("depth.pgm"), "x");
        std::fs::create_dir(dir.path().join("sub.png")).unwrap();
        let ds = open(dir.path(), &OpenOptions::default()).unwrap();
        let names: Vec<String> = (0..ds.len())
            .map(|i| {
                ds.rgb_path(i)
                    .file_name()
                    .unwrap()
                    .to_string_lossy()
                    .into_owned()
            })
            .collect();
        assert_eq!(names, vec!["1.PPM", "2.jpg", "3.jpeg", "10.png"]);
        assert!(!ds.has_depth() && !ds.has_poses() && !ds.has_timestamps());
        assert!(ds.intrinsics().is_none());
        assert_eq!(ds.frame(0).unwrap().rgb.dimensions(), (5, 4));
    }

    #[test]
    fn empty_folder_names_path() {
        let dir = tempfile::tempdir().unwrap();
        let err = read(dir.path()).err().unwrap().to_string();
        assert!(err.contains(&dir.path().display().to_string()), "{err}");
    }
}
