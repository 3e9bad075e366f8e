//! The demonstration annotation (the R2RGen paper's JSON format): object
//! masks, the arms used, and the segments — skills with their target and
//! in-hand objects, and the motions between them.
//!
//! ```json
//! {
//!   "masks": { "1": "masks/1.png", "2": "masks/2.png" },
//!   "arms": ["right"],
//!   "annotations": [
//!     { "frame": 14, "type": "motion" },
//!     { "frame": 22, "type": "skill", "target": [1], "hand": [] },
//!     { "frame": 40, "type": "motion" },
//!     { "frame": 47, "type": "skill", "target": [2], "hand": [1] }
//!   ]
//! }
//! ```
//!
//! Conventions: object ids are 1..K; `frame` is the LAST frame of the segment
//! (inclusive), segments are contiguous, the first starts at frame 0 and the
//! last ends at the last frame. A single-arm demo writes `hand` (or
//! `right_hand`); a bimanual demo writes `left_hand` and `right_hand`.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// Segment type.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SegmentKind {
    /// Contact-rich part: grasp, place, insert, turn.
    Skill,
    /// Free-space motion between skills.
    Motion,
}

/// One annotated segment.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Segment {
    /// Last frame of the segment (inclusive).
    pub frame: usize,
    /// Skill or motion.
    #[serde(rename = "type")]
    pub kind: SegmentKind,
    /// Objects the skill acts on (not in hand).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub target: Vec<u32>,
    /// Objects in the (single) hand during the skill.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub hand: Vec<u32>,
    /// Objects in the left hand (bimanual).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub left_hand: Vec<u32>,
    /// Objects in the right hand (bimanual; same as `hand` for one arm).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub right_hand: Vec<u32>,
}

impl Segment {
    /// All objects in any hand.
    pub fn in_hand(&self) -> impl Iterator<Item = u32> + '_ {
        self.hand
            .iter()
            .chain(&self.left_hand)
            .chain(&self.right_hand)
            .copied()
    }
}

/// The annotation file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Annotation {
    /// Object id → first-frame mask file (relative to the bundle).
    pub masks: BTreeMap<u32, String>,
    /// Arms used (`arm`, or `left` / `right`).
    pub arms: Vec<String>,
    /// Segments in order.
    pub annotations: Vec<Segment>,
}

impl Annotation {
    /// Checks the annotation against a recording of `frames` frames; the
    /// error names the segment and what is wrong.
    pub fn validate(&self, frames: usize) -> Result<(), String> {
        if self.annotations.is_empty() {
            return Err("annotations: no segments".into());
        }
        if self.masks.contains_key(&0) {
            return Err("masks: object ids start at 1".into());
        }
        let mut start = 0usize;
        for (i, s) in self.annotations.iter().enumerate() {
            if s.frame < start {
                return Err(format!(
                    "annotations[{i}]: ends at frame {} before it starts (frame {start}): segments overlap or are out of order",
                    s.frame
                ));
            }
            if s.frame >= frames {
                return Err(format!(
                    "annotations[{i}]: frame {} is out of range (recording has {frames} frames)",
                    s.frame
                ));
            }
            for id in s.target.iter().copied().chain(s.in_hand()) {
                if !self.masks.contains_key(&id) {
                    return Err(format!(
                        "annotations[{i}]: unknown object id {id} (masks has {:?})",
                        self.masks.keys().collect::<Vec<_>>()
                    ));
                }
            }
            match s.kind {
                SegmentKind::Skill if s.target.is_empty() && s.in_hand().next().is_none() => {
                    return Err(format!(
                        "annotations[{i}]: a skill with no objects (target and hands empty)"
                    ));
                }
                SegmentKind::Motion if !s.target.is_empty() => {
                    return Err(format!("annotations[{i}]: a motion has no target"));
                }
                _ => {}
            }
            if !s.hand.is_empty() && (!s.left_hand.is_empty() || !s.right_hand.is_empty()) {
                return Err(format!(
                    "annotations[{i}]: use either hand (one arm) or left_hand/right_hand (two arms)"
                ));
            }
            start = s.frame + 1;
        }
        if start != frames {
            return Err(format!(
                "annotations: segments end at frame {} but the recording has {frames} frames",
                start - 1
            ));
        }
        Ok(())
    }

    /// Frame ranges `(first, last)` of every segment (inclusive).
    pub fn ranges(&self) -> Vec<(usize, usize)> {
        let mut start = 0;
        self.annotations
            .iter()
            .map(|s| {
                let r = (start, s.frame);
                start = s.frame + 1;
                r
            })
            .collect()
    }
}
