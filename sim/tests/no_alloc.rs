//! Stepping never allocates after construction (a counting global allocator; this test
//! is alone in its binary so no other test's allocations are counted).

use sim::scripted::RandomPolicy;
use sim::{EnvConfig, FilterKind, StepOutput, VecEnv};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

struct Counting;
static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCS: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn step_never_allocates_after_construction() {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    // Every pool thread has started (a thread's start allocates its registry entry): on
    // a loaded machine the second one could still be starting when counting began.
    pool.broadcast(|_| ());
    pool.install(|| {
        for filter in [FilterKind::Paper, FilterKind::Braking, FilterKind::Off] {
            let mut cfg = EnvConfig::default();
            cfg.safety.filter = filter;
            cfg.sensing.lidar_senses_agents = filter == FilterKind::Off;
            let mut envs = VecEnv::new(&cfg, 256, 3).unwrap();
            let mut out = StepOutput::new(envs.layout());
            let mut policy = RandomPolicy::for_vec_env(4, &envs);
            let mut actions = vec![0.0; envs.layout().actions_len()];
            envs.observe(out.buffers()).unwrap();
            for _ in 0..20 {
                policy.act(&mut actions);
                envs.step(&actions, out.buffers()).unwrap();
            }
            let mut resets = 0;
            for _ in 0..300 {
                policy.act(&mut actions);
                COUNTING.store(true, Ordering::SeqCst);
                envs.step(&actions, out.buffers()).unwrap();
                COUNTING.store(false, Ordering::SeqCst);
                resets += out.done.iter().filter(|d| **d == 1).count();
            }
            assert!(resets >= 256, "{filter:?}: the counted steps include resets ({resets})");
            assert_eq!(ALLOCS.load(Ordering::SeqCst), 0, "{filter:?}: allocations while stepping");
        }
    });
}
