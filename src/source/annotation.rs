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

#[cfg(test)]
mod tests {
    //! Each rule of the format broken alone (and its boundary kept), on a
    //! two-object, 20-frame demonstration: motion 0-4, grasp 5-9 (target 1),
    //! carry 10-14 (1 in hand), place 15-19 (target 2, 1 in hand).
    use super::*;

    fn seg(frame: usize, kind: SegmentKind, target: &[u32], hand: &[u32]) -> Segment {
        Segment {
            frame,
            kind,
            target: target.to_vec(),
            hand: hand.to_vec(),
            left_hand: vec![],
            right_hand: vec![],
        }
    }

    fn good() -> Annotation {
        use SegmentKind::*;
        Annotation {
            masks: [(1, "masks/1.png".into()), (2, "masks/2.png".into())].into(),
            arms: vec!["arm".into()],
            annotations: vec![
                seg(4, Motion, &[], &[]),
                seg(9, Skill, &[1], &[]),
                seg(14, Motion, &[], &[1]),
                seg(19, Skill, &[2], &[1]),
            ],
        }
    }

    fn refused(a: &Annotation, frames: usize, needle: &str) {
        match a.validate(frames) {
            Ok(()) => panic!("accepted, expected an error with {needle:?}"),
            Err(e) => assert!(e.contains(needle), "{e:?} lacks {needle:?}"),
        }
    }

    #[test]
    fn the_example_is_valid_and_its_ranges_are_inclusive_and_contiguous() {
        let a = good();
        assert_eq!(a.validate(20), Ok(()));
        assert_eq!(a.ranges(), vec![(0, 4), (5, 9), (10, 14), (15, 19)]);
        let b = Annotation {
            annotations: vec![
                seg(0, SegmentKind::Motion, &[], &[]),
                seg(3, SegmentKind::Skill, &[2], &[]),
            ],
            ..good()
        };
        // a one-frame segment at frame 0 is a segment
        assert_eq!(b.validate(4), Ok(()));
        assert_eq!(b.ranges(), vec![(0, 0), (1, 3)]);
    }

    #[test]
    fn segments_must_cover_the_recording_in_order_without_overlap() {
        refused(
            &Annotation {
                annotations: vec![],
                ..good()
            },
            20,
            "no segments",
        );
        // the last segment must end at the last frame: one frame short, one over
        refused(
            &good(),
            21,
            "segments end at frame 19 but the recording has 21 frames",
        );
        refused(
            &good(),
            19,
            "annotations[3]: frame 19 is out of range (recording has 19 frames)",
        );
        // out of order: the third ends before it starts
        let mut a = good();
        a.annotations[2].frame = 8;
        refused(
            &a,
            20,
            "annotations[2]: ends at frame 8 before it starts (frame 10)",
        );
        // ending where the previous ended is an overlap too; one frame later is not
        a.annotations[2].frame = 9;
        refused(&a, 20, "annotations[2]");
        a.annotations[2].frame = 10;
        assert_eq!(a.validate(20), Ok(()));
    }

    #[test]
    fn object_ids_are_1_to_k_and_every_one_used_has_a_mask() {
        let mut a = good();
        a.masks.insert(0, "masks/0.png".into());
        refused(&a, 20, "masks: object ids start at 1");
        for field in 0..4 {
            let mut a = good();
            let s = &mut a.annotations[1];
            match field {
                0 => s.target = vec![7],
                1 => s.hand = vec![7],
                2 => s.left_hand = vec![7],
                _ => s.right_hand = vec![7],
            }
            refused(
                &a,
                20,
                "annotations[1]: unknown object id 7 (masks has [1, 2])",
            );
        }
    }

    #[test]
    fn a_skill_needs_an_object_and_a_motion_no_target() {
        use SegmentKind::*;
        let mut a = good();
        a.annotations[1] = seg(9, Skill, &[], &[]);
        refused(&a, 20, "annotations[1]: a skill with no objects");
        // an object in any one hand is enough for a skill
        for hand in 0..3 {
            let mut s = seg(9, Skill, &[], &[]);
            match hand {
                0 => s.hand = vec![2],
                1 => s.left_hand = vec![2],
                _ => s.right_hand = vec![2],
            }
            a.annotations[1] = s;
            assert_eq!(a.validate(20), Ok(()), "hand {hand}");
        }
        let mut a = good();
        a.annotations[2] = seg(14, Motion, &[2], &[1]);
        refused(&a, 20, "annotations[2]: a motion has no target");
    }

    #[test]
    fn one_arm_writes_hand_and_two_arms_left_and_right_never_both() {
        for other in 0..2 {
            let mut a = good();
            let s = &mut a.annotations[3];
            if other == 0 {
                s.left_hand = vec![2];
            } else {
                s.right_hand = vec![2];
            }
            refused(
                &a,
                20,
                "annotations[3]: use either hand (one arm) or left_hand/right_hand",
            );
        }
        let mut a = good();
        let s = &mut a.annotations[3];
        s.hand.clear();
        s.left_hand = vec![1];
        s.right_hand = vec![2];
        assert_eq!(a.validate(20), Ok(()));
        assert_eq!(a.annotations[3].in_hand().collect::<Vec<_>>(), vec![1, 2]);
        let s = seg(0, SegmentKind::Skill, &[], &[2]);
        assert_eq!(s.in_hand().collect::<Vec<_>>(), vec![2]);
    }
}
