//! Sliding windows of keyframes (paper §III-B): the first window collects `w` keyframes; every
//! later window starts with the previous window's last keyframe and collects `w` new ones, so
//! consecutive windows share exactly one keyframe (used for scale alignment, Eq. 5).

/// Keyframe ids grouped into windows. Ids are the caller's (e.g. keyframe indices).
#[derive(Clone, Debug)]
pub struct SlidingWindows {
    size: usize,
    done: Vec<Vec<u32>>,
    active: Vec<u32>,
}

/// What adding a keyframe did.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum WindowEvent {
    /// The keyframe joined the active window, which is not full yet.
    Extended,
    /// The keyframe filled the active window (returned); a new window starting with this
    /// keyframe is now active.
    Completed(Vec<u32>),
}

impl SlidingWindows {
    /// `size` = w, new keyframes per window (reference code: 8 on TUM, 16 on Replica).
    pub fn new(size: usize) -> Self {
        assert!(size >= 1, "a window holds at least one new keyframe");
        Self {
            size,
            done: Vec::new(),
            active: Vec::new(),
        }
    }

    pub fn size(&self) -> usize {
        self.size
    }

    /// The active window, the shared keyframe first (when there is a previous window).
    pub fn active(&self) -> &[u32] {
        &self.active
    }

    /// Completed windows, oldest first.
    pub fn completed(&self) -> &[Vec<u32>] {
        &self.done
    }

    /// The keyframe shared with the previous window, if the active window has one.
    pub fn shared(&self) -> Option<u32> {
        (!self.done.is_empty()).then(|| self.active[0])
    }

    pub fn add(&mut self, keyframe: u32) -> WindowEvent {
        self.active.push(keyframe);
        let full = if self.done.is_empty() {
            self.size
        } else {
            self.size + 1
        };
        if self.active.len() < full {
            return WindowEvent::Extended;
        }
        let window = std::mem::replace(&mut self.active, vec![keyframe]);
        self.done.push(window.clone());
        WindowEvent::Completed(window)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_share_one_keyframe() {
        let mut w = SlidingWindows::new(3);
        assert_eq!(w.add(0), WindowEvent::Extended);
        assert_eq!(w.add(1), WindowEvent::Extended);
        assert_eq!(w.shared(), None);
        assert_eq!(w.add(2), WindowEvent::Completed(vec![0, 1, 2]));
        assert_eq!(w.active(), &[2]);
        assert_eq!(w.shared(), Some(2));
        for k in 3..5 {
            assert_eq!(w.add(k), WindowEvent::Extended);
        }
        // The second window holds w + 1 = 4 keyframes, the first being the shared one.
        assert_eq!(w.add(5), WindowEvent::Completed(vec![2, 3, 4, 5]));
        assert_eq!(w.completed().len(), 2);
        assert_eq!(w.active(), &[5]);
    }

    #[test]
    fn window_of_one() {
        let mut w = SlidingWindows::new(1);
        assert_eq!(w.add(7), WindowEvent::Completed(vec![7]));
        assert_eq!(w.add(8), WindowEvent::Completed(vec![7, 8]));
    }
}
