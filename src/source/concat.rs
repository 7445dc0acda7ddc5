//! Several recordings read as one, each after the other: the recording
//! `kinectd merge` runs the post-session stage on. Frame `k` of the whole is
//! frame `k − start` of the part it falls in; the parts come in the order
//! given (the caller puts them in time order).

use std::ops::Range;

use super::{FrameReader, SourceError, SourceInfo, SourceKind};
use crate::frame::Frame;

/// The parts read as one; see the module docs.
pub struct Concatenated {
    parts: Vec<Box<dyn FrameReader>>,
    /// The first frame of each part in the whole, and the whole's length last.
    starts: Vec<usize>,
    info: SourceInfo,
}

impl Concatenated {
    pub fn new(parts: Vec<Box<dyn FrameReader>>) -> Self {
        let mut starts = vec![0];
        for p in &parts {
            starts.push(starts[starts.len() - 1] + p.len());
        }
        let len = starts[starts.len() - 1];
        let sum = |f: fn(&SourceInfo) -> usize| parts.iter().map(|p| f(p.info())).sum();
        let info = SourceInfo {
            kind: SourceKind::Merged,
            path: None,
            frames: Some(len),
            unpaired_rgb: sum(|i| i.unpaired_rgb),
            unpaired_depth: sum(|i| i.unpaired_depth),
            depth_only: sum(|i| i.depth_only),
            groundtruth: None,
            live: false,
            device_serial: None,
        };
        Self {
            parts,
            starts,
            info,
        }
    }

    /// The frames of each part in the whole.
    pub fn ranges(&self) -> Vec<Range<usize>> {
        self.starts.windows(2).map(|w| w[0]..w[1]).collect()
    }

    /// The part frame `index` of the whole falls in, and its index there.
    fn locate(&self, index: usize) -> Option<(usize, usize)> {
        let part = self
            .starts
            .partition_point(|&s| s <= index)
            .checked_sub(1)?;
        (index < self.starts[self.starts.len() - 1]).then(|| (part, index - self.starts[part]))
    }
}

impl FrameReader for Concatenated {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn len(&self) -> usize {
        self.starts[self.starts.len() - 1]
    }

    fn timestamp(&self, index: usize) -> f64 {
        match self.locate(index) {
            Some((p, k)) => self.parts[p].timestamp(k),
            None => f64::NAN,
        }
    }

    fn read(&self, index: usize) -> Result<Frame, SourceError> {
        let Some((p, k)) = self.locate(index) else {
            return Err(SourceError::BadFrame {
                index,
                reason: format!("past the last of the {} frames", self.len()),
            });
        };
        match self.parts[p].read(k) {
            Ok(mut frame) => {
                frame.index = index;
                Ok(frame)
            }
            Err(SourceError::BadFrame { reason, .. }) => Err(SourceError::BadFrame {
                index,
                reason: format!("frame {k} of part {}: {reason}", p + 1),
            }),
            Err(e) => Err(e),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{DepthImage, DepthUnits, Timestamp};

    /// A part of `n` frames at `t0 + k` seconds.
    struct Part {
        info: SourceInfo,
        t0: f64,
        n: usize,
    }

    impl FrameReader for Part {
        fn info(&self) -> &SourceInfo {
            &self.info
        }
        fn len(&self) -> usize {
            self.n
        }
        fn timestamp(&self, index: usize) -> f64 {
            self.t0 + index as f64
        }
        fn read(&self, index: usize) -> Result<Frame, SourceError> {
            if index >= self.n {
                return Err(SourceError::BadFrame {
                    index,
                    reason: "no such frame".into(),
                });
            }
            let t = Timestamp(self.timestamp(index));
            Ok(Frame {
                index,
                timestamp: t,
                depth_ticks: None,
                rgb_ticks: None,
                rgb_timestamp: t,
                rgb: None,
                depth: DepthImage {
                    width: 1,
                    height: 1,
                    data: vec![0].into(),
                    units: DepthUnits::RawDisparity,
                },
            })
        }
    }

    fn part(t0: f64, n: usize) -> Box<dyn FrameReader> {
        Box::new(Part {
            info: SourceInfo {
                kind: SourceKind::Fakenect,
                path: None,
                frames: Some(n),
                unpaired_rgb: 1,
                unpaired_depth: 0,
                depth_only: 0,
                groundtruth: None,
                live: false,
                device_serial: None,
            },
            t0,
            n,
        })
    }

    #[test]
    fn frames_of_the_parts_follow_each_other() {
        let whole = Concatenated::new(vec![
            part(0.0, 3),
            part(100.0, 2),
            part(200.0, 0),
            part(300.0, 1),
        ]);
        assert_eq!(whole.len(), 6);
        assert_eq!(whole.ranges(), vec![0..3, 3..5, 5..5, 5..6]);
        let times: Vec<f64> = (0..6).map(|k| whole.timestamp(k)).collect();
        assert_eq!(times, vec![0.0, 1.0, 2.0, 100.0, 101.0, 300.0]);
        let f = whole.read(4).unwrap();
        assert_eq!((f.index, f.timestamp.0), (4, 101.0));
        assert_eq!(whole.info().unpaired_rgb, 4);
        assert_eq!(whole.info().kind, SourceKind::Merged);
        let e = whole.read(6).unwrap_err().to_string();
        assert!(e.contains("6") && e.contains("past the last"), "{e}");
        assert!(whole.timestamp(6).is_nan());
    }
}
