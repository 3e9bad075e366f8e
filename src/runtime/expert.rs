//! The `expert` policy: the sim's scripted expert answering through the
//! chunked interface, so that the whole loop (splicing, interpolation, IK,
//! the safety filter) is validated end to end without a trained model. It
//! plans once from the sim's true state at the start (privileged, through
//! [`SimProbe`]) and returns, for the observation of tick `t`, the plan's
//! commands `t .. t + Ta` as rows of the dataset's layout.

use super::{ChunkPolicy, Observation, RuntimeError};
use crate::dataset::StateLayout;
use crate::drivers::sim::SimProbe;
use crate::sim::expert::{Command, plan};

/// The scripted expert as a chunked policy.
pub struct ExpertPolicy {
    rows: Vec<Vec<f32>>,
    chunk: usize,
    tick: usize,
}

impl ExpertPolicy {
    /// Plans the probe's task from its state now; chunks of `chunk` rows in `layout`.
    pub fn new(probe: &SimProbe, layout: &StateLayout, chunk: usize) -> Result<Self, RuntimeError> {
        let task = probe.task();
        let start: Vec<Command> = probe
            .tcps()?
            .into_iter()
            .map(|(world_from_ee, width)| Command {
                world_from_ee,
                width,
            })
            .collect();
        let p = plan(&task, &probe.arm_names(), &start, &probe.object_poses());
        let bases = probe.world_from_arm_bases();
        let mut rows = Vec::with_capacity(p.commands.len());
        for c in &p.commands {
            let mut row = Vec::with_capacity(layout.dims());
            for (k, cmd) in c.iter().enumerate() {
                let base_from_ee = bases[k].inverse() * cmd.world_from_ee;
                layout.push_arm(k, &base_from_ee, cmd.width, &mut row);
            }
            rows.push(row);
        }
        if rows.is_empty() {
            return Err(RuntimeError::Policy(format!(
                "the expert has no plan for {}",
                task.name
            )));
        }
        Ok(Self {
            rows,
            chunk: chunk.max(1),
            tick: 0,
        })
    }

    /// Ticks of the plan.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// Whether the plan is empty (never: [`Self::new`] refuses that).
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }
}

impl ChunkPolicy for ExpertPolicy {
    fn name(&self) -> &str {
        "expert"
    }

    fn observe(&mut self, obs: &Observation<'_>) -> Result<(), RuntimeError> {
        self.tick = obs.tick;
        Ok(())
    }

    fn predict(&mut self, rows: &mut Vec<Vec<f32>>) -> Result<(), RuntimeError> {
        let last = self.rows.len() - 1;
        for k in 0..self.chunk {
            rows.push(self.rows[(self.tick + k).min(last)].clone());
        }
        Ok(())
    }

    fn done(&self) -> bool {
        self.tick >= self.rows.len()
    }
}
