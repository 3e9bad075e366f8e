//! Inverse kinematics: closed-form for UR arms (all 8 branches), damped
//! least squares for any chain, and trajectory IK with continuity.

use std::f64::consts::{PI, TAU};

use nalgebra::{
    Isometry3, Matrix3, Matrix4, Matrix6, Matrix6xX, Translation3, UnitQuaternion, Vector3, Vector6,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{Chain, RobotError};

/// Why an IK query failed. Every variant carries the target so a log line
/// alone tells which pose failed.
#[derive(Debug, Clone, thiserror::Error)]
pub enum IkError {
    /// No joint configuration within limits reaches the target.
    #[error(
        "IK failed for base_from_tip target xyz ({:.4}, {:.4}, {:.4}) m: {reason}; best residual {residual_m:.3e} m / {residual_rad:.3e} rad",
        target.translation.x, target.translation.y, target.translation.z
    )]
    Unreachable {
        /// The requested `base_from_tip`.
        target: Isometry3<f64>,
        /// Position residual of the best attempt (metres; inf when no candidate existed).
        residual_m: f64,
        /// Rotation residual of the best attempt (radians).
        residual_rad: f64,
        /// Which step failed.
        reason: String,
    },
    /// In a trajectory, the nearest solution jumps more than allowed from the previous frame.
    #[error(
        "IK branch flip at frame {frame}: joint {joint} jumps {jump:.3} rad (max {max:.3}); target xyz ({:.4}, {:.4}, {:.4}) m",
        target.translation.x, target.translation.y, target.translation.z
    )]
    BranchFlip {
        /// Frame index in the trajectory.
        frame: usize,
        /// Joint name.
        joint: String,
        /// Jump (radians or metres).
        jump: f64,
        /// The allowed per-frame step.
        max: f64,
        /// The frame's `base_from_tip` target.
        target: Isometry3<f64>,
    },
    /// A trajectory frame failed.
    #[error("IK failed at trajectory frame {frame}: {error}")]
    Frame {
        /// Frame index.
        frame: usize,
        /// The failure.
        error: Box<IkError>,
    },
    /// The seed has the wrong length.
    #[error("IK seed has {got} values, chain has {expected} joints")]
    SeedLength {
        /// Chain DOF.
        expected: usize,
        /// Seed length.
        got: usize,
    },
}

/// An IK solver for one chain: `base_from_tip` target → joint vector.
pub trait IkSolver {
    /// The chain solved for.
    fn chain(&self) -> &Chain;
    /// One solution within limits, nearest to `seed` (the previous frame),
    /// whose FK matches `target` within the solver's tolerance.
    fn solve(&self, target: &Isometry3<f64>, seed: &[f64]) -> Result<Vec<f64>, IkError>;
}

/// Wraps an angle to `(-π, π]` (finite input; exact for |a| < 2⁶³·2π).
#[inline]
pub fn wrap_to_pi(a: f64) -> f64 {
    // truncation is one SSE2 instruction; `%` would call fmod
    let mut r = a - TAU * ((a / TAU) as i64 as f64);
    if r <= -PI {
        r += TAU;
    } else if r > PI {
        r -= TAU;
    }
    r
}

/// Standard-DH parameters of a UR arm (UR's published table, metres):
/// `a = [0, a2, a3, 0, 0, 0]`, `d = [d1, 0, 0, d4, d5, d6]`,
/// `alpha = [π/2, 0, 0, π/2, −π/2, 0]`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct UrDhParams {
    /// Base to shoulder height.
    pub d1: f64,
    /// Upper-arm length (negative in UR's table).
    pub a2: f64,
    /// Forearm length (negative in UR's table).
    pub a3: f64,
    /// Shoulder-to-wrist lateral offset.
    pub d4: f64,
    /// Wrist 1 → wrist 2 offset.
    pub d5: f64,
    /// Wrist 2 → flange offset.
    pub d6: f64,
}

impl UrDhParams {
    /// The UR5e (Universal Robots, "DH parameters for calculations of kinematics and dynamics").
    pub const UR5E: Self = Self {
        d1: 0.1625,
        a2: -0.425,
        a3: -0.3922,
        d4: 0.1333,
        d5: 0.0997,
        d6: 0.0996,
    };

    /// `frame(i-1)_from_frame(i)` of joint `i` (0-based) at angle `theta`.
    #[inline]
    pub fn link_transform(&self, i: usize, theta: f64) -> Isometry3<f64> {
        let (a, d, alpha) = match i {
            0 => (0.0, self.d1, PI / 2.0),
            1 => (self.a2, 0.0, 0.0),
            2 => (self.a3, 0.0, 0.0),
            3 => (0.0, self.d4, PI / 2.0),
            4 => (0.0, self.d5, -PI / 2.0),
            _ => (0.0, self.d6, 0.0),
        };
        // Rz(theta) Tz(d) Tx(a) Rx(alpha)
        let rz = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), theta);
        let rx = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), alpha);
        let t = rz * Vector3::new(a, 0.0, 0.0) + Vector3::new(0.0, 0.0, d);
        Isometry3::from_parts(Translation3::from(t), rz * rx)
    }

    /// `dh0_from_dh6` at joint angles `q`.
    pub fn fk(&self, q: &[f64; 6]) -> Isometry3<f64> {
        (0..6).fold(Isometry3::identity(), |acc, i| {
            acc * self.link_transform(i, q[i])
        })
    }
}

/// Closed-form IK of a UR arm. The chain's FK must factor as
/// `base_from_tip(q) = base_from_dh0 * dh0_from_dh6(q) * dh6_from_tip`;
/// [`UrAnalyticIk::new`] derives `dh6_from_tip` at q = 0 and verifies the
/// factorisation at random configurations, so a URDF that does not match
/// the DH table is refused instead of producing wrong answers.
#[derive(Debug, Clone)]
pub struct UrAnalyticIk {
    chain: Chain,
    dh: UrDhParams,
    base_from_dh0: Isometry3<f64>,
    dh0_from_base: Isometry3<f64>,
    dh6_from_tip: Isometry3<f64>,
    tip_from_dh6: Isometry3<f64>,
    lower: [f64; 6],
    upper: [f64; 6],
    /// Position tolerance of the FK check of a returned solution (metres).
    pub tol_m: f64,
    /// Rotation tolerance of that check (radians).
    pub tol_rad: f64,
}

impl UrAnalyticIk {
    /// Builds the solver for a 6-joint `chain` with `dh` and `base_from_dh0`
    /// (for UR descriptions, a yaw of π: `base_link` faces the opposite way of
    /// UR's DH base frame), verifying the factorisation to 1e-9.
    pub fn new(
        chain: Chain,
        dh: UrDhParams,
        base_from_dh0: Isometry3<f64>,
    ) -> Result<Self, RobotError> {
        if chain.dof() != 6 {
            return Err(RobotError::InvalidArgument {
                name: "ur_analytic chain",
                why: format!(
                    "needs 6 joints, chain {} -> {} has {}",
                    chain.base_link,
                    chain.tip_link,
                    chain.dof()
                ),
            });
        }
        let zero = [0.0; 6];
        let dh6_from_tip = (base_from_dh0 * dh.fk(&zero)).inverse() * chain.fk_unchecked(&zero);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..16 {
            let q: [f64; 6] = std::array::from_fn(|_| rng.random_range(-PI..PI));
            let a = chain.fk_unchecked(&q);
            let b = base_from_dh0 * dh.fk(&q) * dh6_from_tip;
            let (dt, dr) = crate::geom::pose_error(&a, &b);
            if dt > 1e-9 || dr > 1e-9 {
                return Err(RobotError::InvalidArgument {
                    name: "ur_analytic DH parameters",
                    why: format!(
                        "chain {} -> {} does not match the DH table (error {dt:.2e} m / {dr:.2e} rad at q = {q:?})",
                        chain.base_link, chain.tip_link
                    ),
                });
            }
        }
        let lower = std::array::from_fn(|i| chain.joints[i].lower);
        let upper = std::array::from_fn(|i| chain.joints[i].upper);
        Ok(Self {
            dh,
            base_from_dh0,
            dh0_from_base: base_from_dh0.inverse(),
            dh6_from_tip,
            tip_from_dh6: dh6_from_tip.inverse(),
            chain,
            lower,
            upper,
            tol_m: 1e-7,
            tol_rad: 1e-7,
        })
    }

    /// The DH parameters.
    pub fn dh(&self) -> &UrDhParams {
        &self.dh
    }

    /// `base_from_dh0`.
    pub fn base_from_dh0(&self) -> &Isometry3<f64> {
        &self.base_from_dh0
    }

    /// `dh6_from_tip`: the chain tip in UR's DH frame 6 (the flange).
    pub fn dh6_from_tip(&self) -> &Isometry3<f64> {
        &self.dh6_from_tip
    }

    /// All closed-form solutions for `base_from_tip` = `target` that lie
    /// within the joint limits (up to 8, one per branch: shoulder, wrist,
    /// elbow), each joint shifted by multiples of 2π to the value nearest
    /// `seed` that the limits allow. At a wrist singularity (|sin θ5| below
    /// 1e-9: joint axes 4 and 6 in line, θ6 free) θ6 is the seed's, or the
    /// nearest to it that has a solution. Returns an empty vector when
    /// unreachable.
    pub fn solve_all(&self, target: &Isometry3<f64>, seed: &[f64; 6]) -> Vec<[f64; 6]> {
        let mut out = Vec::with_capacity(8);
        self.solve_all_into(target, seed, &mut out);
        out
    }

    /// [`Self::solve_all`] into a reused vector.
    pub fn solve_all_into(
        &self,
        target: &Isometry3<f64>,
        seed: &[f64; 6],
        out: &mut Vec<[f64; 6]>,
    ) {
        out.clear();
        let dh = &self.dh;
        let t06 = (self.dh0_from_base * target * self.tip_from_dh6).to_homogeneous();
        let (px, py) = (t06[(0, 3)], t06[(1, 3)]);
        // wrist centre (frame 5 origin) = p - d6 z6
        let p05x = px - dh.d6 * t06[(0, 2)];
        let p05y = py - dh.d6 * t06[(1, 2)];
        let rho = p05x.hypot(p05y);
        if rho < dh.d4.abs() || rho < 1e-12 {
            return;
        }
        let psi = p05y.atan2(p05x);
        let phi = (dh.d4 / rho).clamp(-1.0, 1.0).acos();
        for s1 in [1.0, -1.0] {
            let t1 = psi + s1 * phi + PI / 2.0;
            let (st1, ct1) = t1.sin_cos();
            // (st1, -ct1) is the unit vector along which the wrist centre
            // lies d4 from axis 1 (cos φ = d4 / ρ), so c5 is z6 dotted with
            // it: never beyond ±1 but by rounding, which the clamp takes
            let c5 = ((px * st1 - py * ct1 - dh.d4) / dh.d6).clamp(-1.0, 1.0);
            let a5 = c5.acos();
            // frame 1 from frame 0: inverse of Rz(t1) Tz(d1) Rx(π/2)
            let a1_inv = dh_inverse(st1, ct1, dh.d1, 1.0, 0.0);
            let t16 = a1_inv * t06;
            // rows 0 and 1 of R06 are the x and y axes of frame 0 seen from
            // frame 6: (yn, xn) = sin θ5 (sin θ6, cos θ6) for the upper
            // branch, read off the pose to rounding (1e-16), so |sin θ5| is
            // their norm; near θ5 = 0 or π acos(c5) is not that close (its
            // error is about 1e-16 / θ5, and c5 rounds to ±1 below θ5 = 1e-8),
            // so there θ5 comes from them too
            let yn = -t06[(0, 1)] * st1 + t06[(1, 1)] * ct1;
            let xn = t06[(0, 0)] * st1 - t06[(1, 0)] * ct1;
            let n = yn.hypot(xn);
            // at the singularity the two wrist branches are one (θ5 = ±0, or
            // ±π, one turn apart)
            let wrists: &[f64] = if n < WRIST_SINGULAR {
                &[1.0]
            } else {
                &[1.0, -1.0]
            };
            for &s5 in wrists {
                let st5 = s5 * n;
                let t5 = if n < 1e-4 { st5.atan2(c5) } else { s5 * a5 };
                let wrist = Wrist { t1, t5, st5, c5 };
                if n >= WRIST_SINGULAR {
                    let t6 = (yn / st5).atan2(xn / st5);
                    self.elbow_solutions(&t16, &wrist, t6, seed, out);
                } else {
                    // joint axes 4 and 6 in line: θ6 is free (joints 2-4 follow
                    // it), so keep the seed's, or the nearest to it with a solution
                    self.singular_wrist_solutions(&t16, &wrist, seed, out);
                }
            }
        }
    }

    /// Pushes the (up to two, one per elbow branch) solutions for a given
    /// shoulder and wrist branch and θ6 that lie within the limits; returns
    /// how many.
    fn elbow_solutions(
        &self,
        t16: &Matrix4<f64>,
        w: &Wrist,
        t6: f64,
        seed: &[f64; 6],
        out: &mut Vec<[f64; 6]>,
    ) -> usize {
        let dh = &self.dh;
        let before = out.len();
        let (st6, ct6) = t6.sin_cos();
        // planar 2R problem for joints 2-4 in frame 1: T14 = A1⁻¹ T06 A6⁻¹ A5⁻¹
        let a6_inv = dh_inverse(st6, ct6, dh.d6, 0.0, 1.0);
        // (only the sign of sin θ5 reaches what is read below: A5⁻¹ moves by
        // (0, d5, 0) whatever θ5, and its rotation's error lands in the
        // third row of T14's first column, which Rx(α4) keeps out of θ234)
        let a5_inv = dh_inverse(w.st5, w.c5, dh.d5, -1.0, 0.0);
        let t14 = t16 * a6_inv * a5_inv;
        let (x, y) = (t14[(0, 3)], t14[(1, 3)]);
        let c3 = (x * x + y * y - dh.a2 * dh.a2 - dh.a3 * dh.a3) / (2.0 * dh.a2 * dh.a3);
        if c3.abs() > 1.0 + 1e-12 {
            return 0;
        }
        let c3 = c3.clamp(-1.0, 1.0);
        let a3 = c3.acos();
        let s3abs = (1.0 - c3 * c3).max(0.0).sqrt();
        let t234 = t14[(1, 0)].atan2(t14[(0, 0)]);
        let gamma = y.atan2(x);
        // atan2(-y, x) = -atan2(y, x): one call serves both elbow branches
        let beta = (dh.a3 * s3abs).atan2(dh.a2 + dh.a3 * c3);
        // the elbow straight or folded (θ3 = 0 or π): the two branches are one
        let elbows: &[f64] = if s3abs == 0.0 { &[1.0] } else { &[1.0, -1.0] };
        for &s3 in elbows {
            let t3 = s3 * a3;
            let t2 = gamma - s3 * beta;
            let t4 = t234 - t2 - t3;
            let raw = [w.t1, t2, t3, t4, w.t5, t6];
            if let Some(q) = self.fit_limits(&raw, seed) {
                out.push(q);
            }
        }
        out.len() - before
    }

    /// At a wrist singularity: the solutions for the seed's θ6 (clamped to
    /// its limits) when it has any, else for the θ6 nearest it that has:
    /// searched in steps of 5° to either side, then bisected to 1e-9 rad
    /// towards the seed.
    fn singular_wrist_solutions(
        &self,
        t16: &Matrix4<f64>,
        w: &Wrist,
        seed: &[f64; 6],
        out: &mut Vec<[f64; 6]>,
    ) {
        // a seed outside the limits keeps the nearest θ6 inside them
        let t6 = seed[5].clamp(self.lower[5], self.upper[5]);
        if self.elbow_solutions(t16, w, t6, seed, out) > 0 {
            return;
        }
        let mut scratch = Vec::with_capacity(2);
        let mut has = |t6: f64| {
            scratch.clear();
            self.elbow_solutions(t16, w, t6, seed, &mut scratch) > 0
        };
        const STEP: f64 = PI / 36.0;
        for k in 1..=36 {
            for dir in [1.0, -1.0] {
                let (mut lo, mut hi) = (k as f64 - 1.0, k as f64);
                if !has(t6 + dir * hi * STEP) {
                    continue;
                }
                // lo has none, hi has some: close in on the boundary
                while (hi - lo) * STEP > 1e-9 {
                    let mid = 0.5 * (lo + hi);
                    if has(t6 + dir * mid * STEP) {
                        hi = mid;
                    } else {
                        lo = mid;
                    }
                }
                self.elbow_solutions(t16, w, t6 + dir * hi * STEP, seed, out);
                return;
            }
        }
    }

    /// Shifts each angle by multiples of 2π to the value nearest `seed`
    /// inside the limits; `None` when some joint has no such value.
    fn fit_limits(&self, raw: &[f64; 6], seed: &[f64; 6]) -> Option<[f64; 6]> {
        let mut q = [0.0; 6];
        for i in 0..6 {
            let base = seed[i] + wrap_to_pi(raw[i] - seed[i]);
            let mut best: Option<f64> = None;
            for k in [0.0, -TAU, TAU, -2.0 * TAU, 2.0 * TAU] {
                let v = base + k;
                if v >= self.lower[i] - 1e-12
                    && v <= self.upper[i] + 1e-12
                    && best.is_none_or(|b| (v - seed[i]).abs() < (b - seed[i]).abs())
                {
                    best = Some(v);
                }
            }
            q[i] = best?.clamp(self.lower[i], self.upper[i]);
        }
        Some(q)
    }
}

/// One shoulder and wrist branch of the closed form: θ1, θ5 and the sine
/// and cosine of θ5 (the sine signed by the branch).
struct Wrist {
    t1: f64,
    t5: f64,
    st5: f64,
    c5: f64,
}

/// `|sin θ5|` below which [`UrAnalyticIk`] treats the wrist as singular
/// (joint axes 4 and 6 in line) and keeps the seed's θ6. Far above the
/// rounding of the pose (about 1e-16) and far below what matters: keeping
/// the seed's θ6 there errs by at most `π · 1e-9` rad.
const WRIST_SINGULAR: f64 = 1e-9;

/// Inverse of the standard-DH link transform `Rz(θ) Tz(d) Rx(α)` (a link
/// with `a = 0`: UR's links 1, 5 and 6, the ones the closed form inverts)
/// given `sin θ, cos θ, d, sin α, cos α`, as a 4x4 matrix.
#[inline]
fn dh_inverse(st: f64, ct: f64, d: f64, sa: f64, ca: f64) -> Matrix4<f64> {
    // A = [R p; 0 1] with R = [[ct, -st ca, st sa], [st, ct ca, -ct sa], [0, sa, ca]], p = (0, 0, d)
    let r = Matrix3::new(ct, -st * ca, st * sa, st, ct * ca, -ct * sa, 0.0, sa, ca);
    let p = Vector3::new(0.0, 0.0, d);
    let rt = r.transpose();
    let t = -(rt * p);
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&rt);
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
    m
}

fn dist2(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

impl IkSolver for UrAnalyticIk {
    fn chain(&self) -> &Chain {
        &self.chain
    }

    fn solve(&self, target: &Isometry3<f64>, seed: &[f64]) -> Result<Vec<f64>, IkError> {
        let seed: [f64; 6] = seed.try_into().map_err(|_| IkError::SeedLength {
            expected: 6,
            got: seed.len(),
        })?;
        let mut sols = Vec::with_capacity(8);
        self.solve_all_into(target, &seed, &mut sols);
        let best = sols
            .iter()
            .min_by(|a, b| dist2(*a, &seed).total_cmp(&dist2(*b, &seed)));
        let Some(q) = best else {
            return Err(IkError::Unreachable {
                target: *target,
                residual_m: f64::INFINITY,
                residual_rad: f64::INFINITY,
                reason: "no closed-form branch within joint limits".into(),
            });
        };
        let (dt, dr) = crate::geom::pose_error(&self.chain.fk_unchecked(q), target);
        if dt > self.tol_m || dr > self.tol_rad {
            return Err(IkError::Unreachable {
                target: *target,
                residual_m: dt,
                residual_rad: dr,
                reason: "closed-form solution failed its FK check (numerically singular pose)"
                    .into(),
            });
        }
        Ok(q.to_vec())
    }
}

/// Parameters of [`DlsIk`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct DlsParams {
    /// Iterations per attempt.
    pub max_iters: usize,
    /// Random restarts after the seeded attempt.
    pub restarts: usize,
    /// Initial damping λ (Levenberg-Marquardt style, adapted per step).
    pub damping: f64,
    /// Position tolerance (metres).
    pub tol_m: f64,
    /// Rotation tolerance (radians).
    pub tol_rad: f64,
    /// Largest joint step per iteration (radians / metres).
    pub max_step: f64,
    /// Seed of the restart sampler (same seed, same answers).
    pub seed: u64,
}

impl Default for DlsParams {
    fn default() -> Self {
        Self {
            max_iters: 150,
            restarts: 30,
            damping: 1e-2,
            tol_m: 1e-7,
            tol_rad: 1e-6,
            max_step: 0.4,
            seed: 0,
        }
    }
}

impl DlsParams {
    /// Refuses parameters the solver cannot work with, naming the field:
    /// no iterations, a damping that is not positive (a failed
    /// factorisation multiplies it, so 0 would never recover), tolerances
    /// or a step limit that are not positive and finite.
    pub fn check(&self) -> Result<(), String> {
        if self.max_iters == 0 {
            return Err("max_iters: must be at least 1".into());
        }
        for (name, v) in [
            ("damping", self.damping),
            ("tol_m", self.tol_m),
            ("tol_rad", self.tol_rad),
            ("max_step", self.max_step),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(format!("{name}: must be positive and finite, got {v}"));
            }
        }
        Ok(())
    }
}

/// Damped-least-squares IK for any chain: Levenberg-Marquardt steps
/// `dq = Jᵀ (J Jᵀ + λ² I)⁻¹ e` on the 6-D pose error in the base frame,
/// projected onto the joint limits, from the seed first and then from
/// up to `restarts` random configurations (seeded, deterministic).
#[derive(Debug, Clone)]
pub struct DlsIk {
    chain: Chain,
    /// Solver parameters.
    pub params: DlsParams,
}

impl DlsIk {
    /// A solver for `chain`.
    pub fn new(chain: Chain, params: DlsParams) -> Self {
        Self { chain, params }
    }

    fn pose_err(target: &Isometry3<f64>, cur: &Isometry3<f64>) -> Vector6<f64> {
        let dp = target.translation.vector - cur.translation.vector;
        let dr = (target.rotation * cur.rotation.inverse()).scaled_axis();
        Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
    }

    /// One attempt from `q` (modified in place); returns the final residuals.
    fn attempt(
        &self,
        target: &Isometry3<f64>,
        q: &mut [f64],
        jac: &mut Matrix6xX<f64>,
    ) -> (f64, f64) {
        let p = &self.params;
        let n = q.len();
        let clamp = |q: &mut [f64]| {
            for (v, j) in q.iter_mut().zip(&self.chain.joints) {
                *v = v.clamp(j.lower, j.upper);
            }
        };
        clamp(q);
        let mut e = Self::pose_err(target, &self.chain.fk_jacobian_into(q, jac));
        let mut cost = e.norm_squared();
        let mut lambda = p.damping;
        let mut trial = vec![0.0; n];
        for _ in 0..p.max_iters {
            let (em, er) = (e.fixed_rows::<3>(0).norm(), e.fixed_rows::<3>(3).norm());
            if em <= p.tol_m && er <= p.tol_rad {
                return (em, er);
            }
            let jjt: Matrix6<f64> =
                &*jac * jac.transpose() + Matrix6::identity() * (lambda * lambda);
            let Some(y) = jjt.cholesky().map(|c| c.solve(&e)) else {
                lambda *= 10.0;
                continue;
            };
            let dq = jac.transpose() * y;
            let scale = {
                let m = dq.amax();
                if m > p.max_step { p.max_step / m } else { 1.0 }
            };
            for i in 0..n {
                trial[i] = q[i] + dq[i] * scale;
            }
            clamp(&mut trial);
            let t = self.chain.fk_unchecked(&trial);
            let te = Self::pose_err(target, &t);
            let tc = te.norm_squared();
            if tc < cost {
                q.copy_from_slice(&trial);
                e = Self::pose_err(target, &self.chain.fk_jacobian_into(q, jac));
                cost = e.norm_squared();
                lambda = (lambda * 0.3).max(1e-9);
            } else {
                lambda *= 4.0;
                if lambda > 1e3 {
                    break;
                }
            }
        }
        (e.fixed_rows::<3>(0).norm(), e.fixed_rows::<3>(3).norm())
    }
}

impl IkSolver for DlsIk {
    fn chain(&self) -> &Chain {
        &self.chain
    }

    fn solve(&self, target: &Isometry3<f64>, seed: &[f64]) -> Result<Vec<f64>, IkError> {
        let n = self.chain.dof();
        if seed.len() != n {
            return Err(IkError::SeedLength {
                expected: n,
                got: seed.len(),
            });
        }
        let mut jac = Matrix6xX::zeros(n);
        let mut rng = ChaCha8Rng::seed_from_u64(self.params.seed);
        let mut best: Option<(Vec<f64>, f64, f64)> = None;
        for attempt in 0..=self.params.restarts {
            let mut q: Vec<f64> = if attempt == 0 {
                seed.to_vec()
            } else {
                self.chain
                    .joints
                    .iter()
                    .map(|j| {
                        let (lo, hi) = (j.lower.max(-PI), j.upper.min(PI));
                        if hi > lo {
                            rng.random_range(lo..=hi)
                        } else {
                            lo
                        }
                    })
                    .collect()
            };
            let (em, er) = self.attempt(target, &mut q, &mut jac);
            if em <= self.params.tol_m && er <= self.params.tol_rad {
                return Ok(q);
            }
            if best
                .as_ref()
                .is_none_or(|(_, bm, br)| em + 0.1 * er < bm + 0.1 * br)
            {
                best = Some((q, em, er));
            }
        }
        let (_, residual_m, residual_rad) =
            best.unwrap_or((Vec::new(), f64::INFINITY, f64::INFINITY));
        Err(IkError::Unreachable {
            target: *target,
            residual_m,
            residual_rad,
            reason: format!(
                "damped least squares did not converge in {} attempts",
                self.params.restarts + 1
            ),
        })
    }
}

/// Solves a trajectory of `base_from_tip` targets with continuity: frame 0
/// is seeded with `seed`, each later frame with the previous solution, and
/// a solution whose joint step from the previous frame exceeds `max_step`
/// (radians / metres; e.g. velocity limit × frame period) is reported as a
/// [`IkError::BranchFlip`] instead of being returned.
pub fn solve_trajectory(
    solver: &dyn IkSolver,
    targets: &[Isometry3<f64>],
    seed: &[f64],
    max_step: f64,
) -> Result<Vec<Vec<f64>>, IkError> {
    let mut out: Vec<Vec<f64>> = Vec::with_capacity(targets.len());
    for (frame, target) in targets.iter().enumerate() {
        let prev = out.last().map(|v| v.as_slice()).unwrap_or(seed);
        let q = solver.solve(target, prev).map_err(|e| IkError::Frame {
            frame,
            error: Box::new(e),
        })?;
        if frame > 0 {
            for (i, (a, b)) in q.iter().zip(prev).enumerate() {
                let jump = (a - b).abs();
                if jump > max_step {
                    return Err(IkError::BranchFlip {
                        frame,
                        joint: solver.chain().joints[i].name.clone(),
                        jump,
                        max: max_step,
                        target: *target,
                    });
                }
            }
        }
        out.push(q);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One iteration of [`DlsIk`] from a seed 2 cm and a few degrees off
    /// the target is the Levenberg-Marquardt step of its doc,
    /// `dq = Jᵀ (J Jᵀ + λ² I)⁻¹ e`, with `J` taken here by central
    /// differences of the forward kinematics and `e` the position error and
    /// the rotation vector of `R_target R⁻¹`, both in the base frame.
    #[test]
    fn one_iteration_is_the_damped_least_squares_step() {
        let rig = crate::robot::builtin_rig("piper").unwrap();
        let chain = rig.arms[0].chain.clone();
        let q0 = rig.arms[0].home.clone();
        let start = chain.fk(&q0).unwrap();
        let target = Isometry3::new(Vector3::new(0.02, -0.01, 0.01), Vector3::zeros())
            * start
            * UnitQuaternion::from_scaled_axis(Vector3::new(0.03, 0.0, -0.04));
        for damping in [1e-2, 0.3] {
            let params = DlsParams {
                max_iters: 1,
                restarts: 0,
                max_step: 10.0,
                damping,
                ..Default::default()
            };
            let mut q = q0.clone();
            let mut jac = Matrix6xX::zeros(chain.dof());
            DlsIk::new(chain.clone(), params).attempt(&target, &mut q, &mut jac);
            let h = 1e-6;
            let mut j = Matrix6xX::<f64>::zeros(chain.dof());
            for c in 0..chain.dof() {
                let (mut qp, mut qm) = (q0.clone(), q0.clone());
                qp[c] += h;
                qm[c] -= h;
                let (tp, tm) = (chain.fk(&qp).unwrap(), chain.fk(&qm).unwrap());
                let lin = (tp.translation.vector - tm.translation.vector) / (2.0 * h);
                let ang = (tp.rotation * tm.rotation.inverse()).scaled_axis() / (2.0 * h);
                for r in 0..3 {
                    j[(r, c)] = lin[r];
                    j[(r + 3, c)] = ang[r];
                }
            }
            let dp = target.translation.vector - start.translation.vector;
            let dr = (target.rotation * start.rotation.inverse()).scaled_axis();
            let e = Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z);
            let a = &j * j.transpose() + Matrix6::identity() * (damping * damping);
            let dq = j.transpose() * a.try_inverse().unwrap() * e;
            for c in 0..chain.dof() {
                assert!(
                    (q[c] - q0[c] - dq[c]).abs() < 1e-5,
                    "damping {damping}, joint {c}: stepped {} against {}",
                    q[c] - q0[c],
                    dq[c]
                );
            }
            assert!(dq.amax() > 1e-2, "the step is not trivial: {dq}");
            // a step limit below the step scales the whole step down to it
            let limited = DlsParams {
                max_step: 0.2 * dq.amax(),
                ..params
            };
            let mut ql = q0.clone();
            DlsIk::new(chain.clone(), limited).attempt(&target, &mut ql, &mut jac);
            for c in 0..chain.dof() {
                let want = dq[c] * limited.max_step / dq.amax();
                assert!(
                    (ql[c] - q0[c] - want).abs() < 1e-6,
                    "damping {damping}, joint {c}: limited step {} against {want}",
                    ql[c] - q0[c]
                );
            }
        }
    }
}
