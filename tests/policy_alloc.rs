//! The policy's steady state allocates nothing: a counting global allocator
//! around `push_points` + `predict` with a stub network (the backends' own
//! allocations are theirs; the ort backend runs pre-bound tensors).
//!
//! Only the calling thread is counted: the policy and the stub run there,
//! while the test harness's own threads may allocate at any moment (a CI run
//! once saw 4 such allocations; this thread counted none).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

use glam::Vec3;
use r2rgen::policy::{Backend, Policy, PolicyError, PolicySpec};

struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);
/// The sizes of the first counted allocations, for the failure message.
static SIZES: [AtomicUsize; 8] = [const { AtomicUsize::new(0) }; 8];

thread_local! {
    // const-initialised and without a destructor: reading it never allocates
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

fn count(size: usize) {
    if COUNTING.with(Cell::get) {
        let k = ALLOCS.fetch_add(1, Ordering::Relaxed);
        if let Some(s) = SIZES.get(k) {
            s.store(size, Ordering::Relaxed);
        }
    }
}

// SAFETY: forwards to the system allocator unchanged; only counts calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count(layout.size());
        // SAFETY: same contract as the caller's
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new: usize) -> *mut u8 {
        count(new);
        // SAFETY: same contract as the caller's
        unsafe { System.realloc(ptr, layout, new) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

struct Stub;

impl Backend for Stub {
    fn describe(&self) -> String {
        "stub".into()
    }
    fn threads(&self) -> usize {
        1
    }
    fn encode(&mut self, p: &[f32], s: &[f32], out: &mut [f32]) -> Result<(), PolicyError> {
        let v = p[0] + s[0];
        out.iter_mut().for_each(|o| *o = v);
        Ok(())
    }
    fn denoise(
        &mut self,
        x: &[f32],
        t: i64,
        c: &[f32],
        out: &mut [f32],
    ) -> Result<(), PolicyError> {
        for (o, v) in out.iter_mut().zip(x) {
            *o = 0.9 * v.tanh() + 1e-3 * (t as f32 + c[0]);
        }
        Ok(())
    }
}

#[test]
fn a_warm_policy_allocates_nothing_per_observation_and_prediction() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/tiny_ur5e");
    let spec = PolicySpec::load(&dir).unwrap();
    let mut p = Policy::with_backend(spec.clone(), &dir, Box::new(Stub));
    let pts = vec![Vec3::new(0.1, 0.0, 0.9); spec.num_points];
    let state = vec![0.3; spec.state_dim];
    let mut noise = Vec::new();
    p.noise(1, &mut noise);
    let mut chunk = vec![0.0; spec.n_action_steps * spec.action_dim];
    // warm up: every buffer reaches its size
    for _ in 0..3 {
        p.push_points(&pts, &state).unwrap();
        p.predict(&noise, &mut chunk).unwrap();
    }
    // the counter itself must see an allocation on this thread
    COUNTING.with(|c| c.set(true));
    let probe = std::hint::black_box(vec![1u8; 24]);
    COUNTING.with(|c| c.set(false));
    assert_eq!(
        ALLOCS.swap(0, Ordering::Relaxed),
        1,
        "the counter sees this thread"
    );
    drop(probe);
    COUNTING.with(|c| c.set(true));
    for _ in 0..20 {
        p.push_points(&pts, &state).unwrap();
        p.predict(&noise, &mut chunk).unwrap();
    }
    COUNTING.with(|c| c.set(false));
    let n = ALLOCS.load(Ordering::Relaxed);
    let sizes: Vec<usize> = SIZES
        .iter()
        .take(n)
        .map(|s| s.load(Ordering::Relaxed))
        .collect();
    assert_eq!(
        n, 0,
        "{n} allocations on the policy's thread in 20 observe + predict cycles (sizes {sizes:?})"
    );
    assert!(chunk.iter().all(|v| v.is_finite()));
}
