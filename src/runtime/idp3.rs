//! The iDP3 policy ([`crate::policy::Policy`]) as a chunked policy: each
//! observation's cloud and state row are encoded once into the history
//! (To frames), and a prediction runs the DDIM sampler from noise seeded
//! by the run's seed and the prediction's index, so a run is repeatable.

use super::{ChunkPolicy, Observation, RuntimeError};
use crate::camera::CameraAwareProcessor;
use crate::dataset::StateLayout;
use crate::policy::Policy;

/// An iDP3 model in the loop.
pub struct Idp3Policy {
    policy: Policy,
    seed: u64,
    predictions: u64,
    warmed: bool,
    noise: Vec<f32>,
    chunk: Vec<f32>,
}

impl Idp3Policy {
    /// Wraps `policy`, checking it against the loop: its preprocessing must
    /// be `processor`'s, its state and action widths the layout's.
    pub fn new(
        policy: Policy,
        layout: &StateLayout,
        processor: &CameraAwareProcessor,
        seed: u64,
    ) -> Result<Self, RuntimeError> {
        policy
            .check_processor(processor)
            .map_err(|e| RuntimeError::Policy(e.to_string()))?;
        let s = policy.spec();
        if let Some(r) = s.rotation
            && r != layout.rotation
        {
            return Err(RuntimeError::Config {
                field: "rotation",
                why: format!(
                    "{}: trained on {} rows (policy.json rotation), the loop builds {} rows",
                    policy.dir().display(),
                    r.name(),
                    layout.rotation.name()
                ),
            });
        }
        if s.state_dim != layout.dims() || s.action_dim != layout.dims() {
            return Err(RuntimeError::Config {
                field: "model",
                why: format!(
                    "{}: state {} / action {} columns, the rig's rows have {} ({:?} rotations)",
                    policy.dir().display(),
                    s.state_dim,
                    s.action_dim,
                    layout.dims(),
                    layout.rotation
                ),
            });
        }
        let chunk = vec![0.0; s.n_action_steps * s.action_dim];
        Ok(Self {
            policy,
            seed,
            predictions: 0,
            warmed: false,
            noise: Vec::new(),
            chunk,
        })
    }

    /// The wrapped policy.
    pub fn policy(&self) -> &Policy {
        &self.policy
    }
}

impl ChunkPolicy for Idp3Policy {
    fn name(&self) -> &str {
        "idp3"
    }

    fn observe(&mut self, obs: &Observation<'_>) -> Result<(), RuntimeError> {
        self.policy
            .push_points(&obs.cloud.xyz, obs.state)
            .map_err(|e| RuntimeError::Policy(format!("tick {}: {e}", obs.tick)))
    }

    /// Until warmed once: a model kept loaded (a service's) warms up once.
    fn wants_warm_up(&self) -> bool {
        !self.warmed
    }

    fn reset(&mut self) {
        self.policy.reset();
        self.predictions = 0;
    }

    /// Two predictions on a history of `obs` repeated To times (the first
    /// inference of a session allocates and fills caches); the history is
    /// emptied after, and the sampler's seed sequence is untouched.
    fn warm_up(&mut self, obs: &Observation<'_>) -> Result<usize, RuntimeError> {
        let to = self.policy.spec().n_obs_steps;
        for _ in 0..to {
            self.observe(obs)?;
        }
        let mut chunk = vec![0.0; self.chunk.len()];
        for k in 0..2u64 {
            self.policy.noise(u64::MAX - k, &mut self.noise);
            self.policy
                .predict(&self.noise, &mut chunk)
                .map_err(|e| RuntimeError::Policy(format!("warm-up: {e}")))?;
        }
        self.policy.reset();
        self.warmed = true;
        Ok(2)
    }

    fn predict(&mut self, rows: &mut Vec<Vec<f32>>) -> Result<(), RuntimeError> {
        let seed = self
            .seed
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(self.predictions);
        self.predictions += 1;
        self.policy.noise(seed, &mut self.noise);
        self.policy
            .predict(&self.noise, &mut self.chunk)
            .map_err(|e| RuntimeError::Policy(e.to_string()))?;
        let d = self.policy.spec().action_dim;
        rows.extend(self.chunk.chunks_exact(d).map(|r| r.to_vec()));
        Ok(())
    }
}
