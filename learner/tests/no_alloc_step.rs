//! A MAPPO minibatch step under bf16 products allocates nothing once its buffers have
//! grown to the minibatch's size: forward, backward, gradient sum and Adam reuse them from
//! step to step (a counting global allocator; this test is alone in its binary). The f32
//! path is measured, not held to zero: the `gemm` crate allocates a packing buffer in
//! every product (gemm-common 0.19, `gemm_basic_generic`), ~114 allocations and 4.5 MB
//! per step of 200 frames here.

use actor::Collector;
use learner::algo::mappo::Mappo;
use shared::config::Config;
use shared::rollout::Chunk;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

struct Counting;
static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCS: AtomicU64 = AtomicU64::new(0);
static BYTES: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
            BYTES.fetch_add(l.size() as u64, Ordering::Relaxed);
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
            BYTES.fetch_add(n as u64, Ordering::Relaxed);
        }
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn a_minibatch_step_allocates_nothing_after_the_first_steps() {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let bf16 = shared::model::dense::kernels::effective_precision(shared::config::Precision::Bf16)
        == shared::config::Precision::Bf16;
    for precision in ["bf16", "f32"] {
        let sets = [
            "train.n_envs=40".to_string(),
            "train.frames_per_batch=800".into(),
            "mappo.minibatch_size=200".into(),
            format!("train.precision=\"{precision}\""),
        ];
        let cfg = Config::resolve(None, &sets).unwrap();
        let mut collector = Collector::new(&cfg, 0..40, 20).unwrap();
        let mut mappo = Mappo::new(&cfg).unwrap();
        let layout = collector.chunk_layout();
        let mut chunk = vec![0f32; layout.len()];
        collector.collect(mappo.policy(), &mut chunk).unwrap();
        let batch = mappo.prepare(&[Chunk { layout, data: &chunk, sampled_in: mappo.precision(), lag: 0 }]).unwrap();
        let idx: Vec<u32> = (0..200).collect();
        pool.install(|| {
            for i in 0..3 {
                mappo.minibatch_step(&batch, &idx, i == 0).unwrap();
            }
            ALLOCS.store(0, Ordering::SeqCst);
            BYTES.store(0, Ordering::SeqCst);
            COUNTING.store(true, Ordering::SeqCst);
            // Steps with and without the entropy estimate, as an epoch runs them.
            for i in 0..10 {
                mappo.minibatch_step(&batch, &idx, i % 5 == 0).unwrap();
            }
            COUNTING.store(false, Ordering::SeqCst);
        });
        let (n, bytes) = (ALLOCS.load(Ordering::SeqCst), BYTES.load(Ordering::SeqCst));
        eprintln!("{precision}: {n} allocations ({bytes} bytes) in 10 minibatch steps");
        if precision == "bf16" && bf16 {
            assert_eq!(n, 0, "bf16: {n} allocations ({bytes} bytes) in 10 minibatch steps");
        }
    }
}
