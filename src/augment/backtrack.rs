//! Group-wise backtracking (DESIGN.md, "The method, precisely"): which
//! transform every skill takes, fresh or inherited through the fixed set.

use std::collections::{BTreeMap, BTreeSet};

/// A skill as the backtracking sees it: the objects it acts on and the
/// objects in hand (all hands together).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SkillObjects {
    /// Targets (not in hand).
    pub target: Vec<u32>,
    /// In any hand.
    pub hand: Vec<u32>,
}

/// Where a skill's transform comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TransformOrigin {
    /// A fresh sample `X_i` for this skill's group.
    Fresh,
    /// Inherited from the fresh transform of skill `j` (later in time),
    /// carried by the fixed objects.
    Inherited(usize),
}

/// The backtracking result: per skill, the index of the skill whose fresh
/// transform it uses (itself when fresh), and the fixed set after each step.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Backtrack {
    /// Per skill (time order), the skill index whose `X` it uses.
    pub transform_of: Vec<usize>,
    /// Per skill (time order), fresh or inherited.
    pub origin: Vec<TransformOrigin>,
    /// The fixed set `F` after processing each skill (time order index;
    /// processing runs from the last skill to the first).
    pub fixed_after: Vec<BTreeSet<u32>>,
}

/// Why the backtracking refuses a demonstration.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BacktrackError {
    /// A skill's fixed objects carry different transforms.
    #[error(
        "skill {skill}: its fixed objects carry different transforms ({carried:?}); the skill cannot keep them all"
    )]
    Inconsistent {
        /// Skill index (time order).
        skill: usize,
        /// `(object, skill whose X it carries)`.
        carried: Vec<(u32, usize)>,
    },
}

/// Runs the backtracking over `skills` (time order): from the last skill to
/// the first, group `O_i = target_i ∪ hand_i`; a group disjoint from the
/// fixed set `F` gets a fresh transform, otherwise it inherits the one its
/// fixed objects carry (all the same, else [`BacktrackError::Inconsistent`]);
/// then `F ← (F ∪ target_i) \ hand_i`, the targets carrying the skill's transform.
pub fn backtrack(skills: &[SkillObjects]) -> Result<Backtrack, BacktrackError> {
    let n = skills.len();
    let mut transform_of = vec![0; n];
    let mut origin = vec![TransformOrigin::Fresh; n];
    let mut fixed_after = vec![BTreeSet::new(); n];
    // fixed object -> skill whose fresh X it carries
    let mut fixed: BTreeMap<u32, usize> = BTreeMap::new();
    for i in (0..n).rev() {
        let s = &skills[i];
        let carried: Vec<(u32, usize)> = s
            .target
            .iter()
            .chain(&s.hand)
            .filter_map(|o| fixed.get(o).map(|x| (*o, *x)))
            .collect();
        let x = match carried.first() {
            None => {
                origin[i] = TransformOrigin::Fresh;
                i
            }
            Some((_, x)) => {
                if carried.iter().any(|(_, y)| y != x) {
                    return Err(BacktrackError::Inconsistent { skill: i, carried });
                }
                origin[i] = TransformOrigin::Inherited(*x);
                *x
            }
        };
        transform_of[i] = x;
        for t in &s.target {
            fixed.insert(*t, x);
        }
        for h in &s.hand {
            fixed.remove(h);
        }
        fixed_after[i] = fixed.keys().copied().collect();
    }
    Ok(Backtrack {
        transform_of,
        origin,
        fixed_after,
    })
}

/// For object `id` at rest during segment `seg`, the skill (time-order
/// index) whose transform it takes: the next skill at or after `seg` that
/// involves it, else the last skill that did; `None` if no skill ever does.
/// `skill_segments[i]` is the segment index of skill `i`.
pub fn rest_skill(
    skills: &[SkillObjects],
    skill_segments: &[usize],
    id: u32,
    seg: usize,
) -> Option<usize> {
    let involves = |i: usize| skills[i].target.contains(&id) || skills[i].hand.contains(&id);
    (0..skills.len())
        .find(|&i| skill_segments[i] >= seg && involves(i))
        .or_else(|| (0..skills.len()).rev().find(|&i| involves(i)))
}
