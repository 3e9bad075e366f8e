#!/usr/bin/env python3
"""Reference values for r2rgen's DDIM sampler, computed independently with numpy.

Follows the diffusers DDIM scheduler as iDP3 configures it (facts in the
project's reference notes): 50 train timesteps, squaredcos_cap_v2 betas,
set_alpha_to_one, steps_offset 0, prediction_type "sample", clip_sample to
[-1, 1] AFTER eps is computed from the unclipped x0, eta 0, 10 inference
steps. The "network" is a fixed stub so Rust can evaluate the same function:
    x0_hat = 1.4 * tanh(1.7 * x) + 0.05 * (t / 50) - 0.02 * k
with k the flat index modulo 7; also the same steps with diffusers 0.11.1's
noise direction (the model output itself), and with prediction_type epsilon
and the stub eps_hat = 0.6 * tanh(1.3 * x) - 0.03 * (t / 50).
Writes tests/fixtures/ddim_stub.json.
Usage: python3 tools/ddim_reference.py   (needs numpy)
"""
import json
import math
import pathlib

import numpy as np

T_TRAIN, STEPS, HORIZON, DIM = 50, 10, 16, 10


def alpha_bar(t):
    return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2


betas = np.array([min(1 - alpha_bar((i + 1) / T_TRAIN) / alpha_bar(i / T_TRAIN), 0.999) for i in range(T_TRAIN)])
alphas_cumprod = np.cumprod(1.0 - betas)
final_alpha_cumprod = 1.0
step_ratio = T_TRAIN // STEPS
timesteps = (np.arange(0, STEPS) * step_ratio).round()[::-1].astype(np.int64)


def stub(x, t):
    k = (np.arange(x.size) % 7).reshape(x.shape)
    return 1.4 * np.tanh(1.7 * x) + 0.05 * (t / T_TRAIN) - 0.02 * k


def eps_stub(x, t):
    """For prediction_type epsilon: the stub read as a noise prediction."""
    return 0.6 * np.tanh(1.3 * x) - 0.03 * (t / T_TRAIN)


def sample(initial, variant):
    """Ten DDIM steps (eta 0) from `initial`.

    variant "sample_epsilon": prediction_type sample, eps from the UNCLIPPED
      x0, then x0 clipped (diffusers >= 0.12);
    variant "sample_model_output": prediction_type sample, the model output
      itself as the direction (diffusers 0.11.1's DDIMScheduler.step:
      pred_sample_direction = sqrt(1 - a_prev) * model_output);
    variant "epsilon": prediction_type epsilon, x0 = (x - sqrt(1 - a) eps) / sqrt(a),
      clipped, eps = the model output.
    """
    x = initial.copy()
    trace = []
    for t in timesteps:
        prev = t - step_ratio
        a_t = alphas_cumprod[t]
        a_prev = alphas_cumprod[prev] if prev >= 0 else final_alpha_cumprod
        if variant == "epsilon":
            eps = eps_stub(x, t)
            x0 = (x - math.sqrt(1 - a_t) * eps) / math.sqrt(a_t)
        else:
            x0 = stub(x, t)
            if variant == "sample_model_output":
                eps = x0.copy()
            else:
                eps = (x - math.sqrt(a_t) * x0) / math.sqrt(1 - a_t)
        x0 = np.clip(x0, -1.0, 1.0)
        x = math.sqrt(a_prev) * x0 + math.sqrt(1 - a_prev) * eps
        trace.append(x.reshape(-1).tolist())
    return trace


rng = np.random.default_rng(1234)
initial = rng.standard_normal((HORIZON, DIM))
trace = sample(initial, "sample_epsilon")

out = {
    "num_train_timesteps": T_TRAIN,
    "num_inference_steps": STEPS,
    "horizon": HORIZON,
    "dim": DIM,
    "alphas_cumprod": alphas_cumprod.tolist(),
    "timesteps": timesteps.tolist(),
    "initial": initial.reshape(-1).tolist(),
    "after_each_step": trace,
    "after_each_step_model_output_direction": sample(initial, "sample_model_output"),
    "after_each_step_epsilon_prediction": sample(initial, "epsilon"),
}
path = pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "ddim_stub.json"
path.write_text(json.dumps(out))
print(f"wrote {path}")
