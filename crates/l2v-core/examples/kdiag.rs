use l2v_core::evaluator::synthetic;
use l2v_core::kernel::KernelPath;
use l2v_core::similarity::{BlockScorer, SimilarityMlp};
fn cpu_ns() -> u64 {
    let mut t = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) };
    t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
}
fn main() {


    let models = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/similarity.json");
    let mlp = SimilarityMlp::from_json(&std::fs::read(&models).unwrap()).unwrap();
    let n: usize = std::env::args().nth(1).map(|s| s.parse().unwrap()).unwrap_or(1024);
    let rows = synthetic::robot_log(n, 7);
    let pq = mlp.prepare(&rows[5]);
    let x = l2v_core::similarity::embeddings_as_f32(&rows[..64]);
    println!("stages convert L1 epi1 L2 epi2 all (ns/row): {:?}", l2v_core::kernel::debug_stage_times(&mlp, pq.first_layer_base(), x));
    for path in [KernelPath::Bf16Amx] {
        let block = 256;
        let mut bs = BlockScorer::with_path(path);
        let mut a = vec![0f32; block]; let mut u = vec![0f32; block];
        let mut best = f64::MAX;
        for _ in 0..300 {
            let t0 = cpu_ns();
            for c in rows.chunks(block) { if path.is_fast() { bs.fast_bounds(&pq, c, &mut a, &mut u); } else { bs.score_exact(&pq, c, &mut a); } }
            best = best.min((cpu_ns() - t0) as f64 / n as f64);
        }
        println!("{:?}: {best:.1} ns/row (min)", path);
    }
}
#[allow(dead_code)]
fn stages() {}
