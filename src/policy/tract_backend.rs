//! The pure-Rust backend: tract-onnx (cargo feature `tract`), one thread.
//! It optimizes the encoder only in the split concat->conv form that
//! `tools/idp3_export.py` writes.

use std::path::Path;
use std::sync::Arc;

use tract_onnx::prelude::*;

use super::backend::{Backend, GraphIo, check_io, check_len, copy_checked, encoder_io, unet_io};
use super::{PolicyError, PolicySpec};

fn graph_err(path: &Path, e: impl std::fmt::Display) -> PolicyError {
    PolicyError::Graph {
        path: path.to_path_buf(),
        why: format!("tract: {e}"),
    }
}

fn run_err(e: impl std::fmt::Display) -> PolicyError {
    PolicyError::Runtime {
        backend: "tract",
        why: e.to_string(),
    }
}

struct Graph {
    plan: Arc<TypedRunnableModel>,
    /// Position of each wanted input (spec order) among the graph's inputs.
    order: Vec<usize>,
}

fn load(path: &Path, io: &GraphIo) -> Result<Graph, PolicyError> {
    if !path.is_file() {
        return Err(PolicyError::Missing {
            path: path.to_path_buf(),
        });
    }
    let typed = tract_onnx::onnx()
        .model_for_path(path)
        .and_then(|m| m.into_typed())
        .map_err(|e| graph_err(path, e))?;
    let describe = |outlets: &[OutletId]| -> Result<Vec<(String, Vec<i64>)>, PolicyError> {
        outlets
            .iter()
            .map(|o| {
                let name = typed
                    .outlet_label(*o)
                    .map(str::to_string)
                    .unwrap_or_else(|| typed.node(o.node).name.clone());
                let fact = typed.outlet_fact(*o).map_err(|e| graph_err(path, e))?;
                let shape = fact
                    .shape
                    .as_concrete()
                    .map(|s| s.iter().map(|d| *d as i64).collect())
                    .unwrap_or_default();
                Ok((name, shape))
            })
            .collect()
    };
    let inputs = describe(&typed.inputs)?;
    let outputs = describe(&typed.outputs)?;
    check_io(path, "input", &inputs, &io.inputs)?;
    check_io(path, "output", &outputs, std::slice::from_ref(&io.output))?;
    let order = io
        .inputs
        .iter()
        .filter_map(|(n, _)| inputs.iter().position(|(m, _)| m == n))
        .collect();
    let plan = typed
        .into_optimized()
        .and_then(|m| m.into_runnable())
        .map_err(|e| graph_err(path, e))?;
    Ok(Graph { plan, order })
}

/// The tract backend (see the module docs).
pub struct TractBackend {
    encoder: Graph,
    /// `None` after [`Backend::release_unet`].
    unet: Option<Graph>,
    spec: PolicySpec,
}

impl TractBackend {
    /// Loads and optimizes `dir`'s graphs; tract runs single-threaded here,
    /// whatever `threads` asks.
    pub fn load(dir: &Path, spec: &PolicySpec, _threads: usize) -> Result<Self, PolicyError> {
        Ok(Self {
            encoder: load(&dir.join(&spec.encoder), &encoder_io(spec))?,
            unet: Some(load(&dir.join(&spec.unet), &unet_io(spec))?),
            spec: spec.clone(),
        })
    }
}

fn run(
    graph: &Graph,
    tensors: Vec<Tensor>,
    out: &mut [f32],
    what: &'static str,
) -> Result<(), PolicyError> {
    let mut slots: Vec<Option<Tensor>> = tensors.into_iter().map(Some).collect();
    let mut inputs: TVec<TValue> = TVec::new();
    for pos in 0..slots.len() {
        // graph input `pos` is the spec input whose order entry is `pos`
        let k = graph
            .order
            .iter()
            .position(|p| *p == pos)
            .ok_or_else(|| run_err("input order"))?;
        let t = slots[k].take().ok_or_else(|| run_err("input order"))?;
        inputs.push(t.into_tvalue());
    }
    let result = graph.plan.run(inputs).map_err(run_err)?;
    let first = result.first().ok_or_else(|| run_err("no output"))?;
    let plain = first.try_as_plain_ram().map_err(run_err)?;
    copy_checked(what, plain.as_slice::<f32>().map_err(run_err)?, out)
}

impl Backend for TractBackend {
    fn describe(&self) -> String {
        "tract (tract-onnx 0.23, pure Rust)".into()
    }

    fn threads(&self) -> usize {
        1
    }

    fn encode(
        &mut self,
        points: &[f32],
        state: &[f32],
        features: &mut [f32],
    ) -> Result<(), PolicyError> {
        let s = &self.spec;
        check_len("encoder points", points.len(), s.num_points * 3)?;
        check_len("encoder state", state.len(), s.state_dim)?;
        let p = Tensor::from_shape(&[1, s.num_points, 3], points).map_err(run_err)?;
        let st = Tensor::from_shape(&[1, s.state_dim], state).map_err(run_err)?;
        run(&self.encoder, vec![p, st], features, "encoder features")
    }

    fn denoise(
        &mut self,
        sample: &[f32],
        timestep: i64,
        global_cond: &[f32],
        out: &mut [f32],
    ) -> Result<(), PolicyError> {
        let s = &self.spec;
        check_len("unet sample", sample.len(), s.horizon * s.action_dim)?;
        check_len(
            "unet global_cond",
            global_cond.len(),
            s.n_obs_steps * s.feature_dim,
        )?;
        let x = Tensor::from_shape(&[1, s.horizon, s.action_dim], sample).map_err(run_err)?;
        let t = Tensor::from_shape(&[1], &[timestep]).map_err(run_err)?;
        let c = Tensor::from_shape(&[1, s.n_obs_steps * s.feature_dim], global_cond)
            .map_err(run_err)?;
        let unet = self
            .unet
            .as_ref()
            .ok_or_else(|| run_err("the UNet graph was released"))?;
        run(unet, vec![x, t, c], out, "unet output")
    }

    fn release_unet(&mut self) {
        self.unet = None;
    }
}
