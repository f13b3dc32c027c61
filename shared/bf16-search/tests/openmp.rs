//! The bf16 route multiplies on the calling thread only. Its own test binary, so that no other
//! test starts threads while this one counts them.

use half::f16;
use quarry_bf16_search::TorchBf16;
use quarry_features::search::{Scorer, BLOCK};

/// Threads of this process.
fn threads() -> usize {
    std::fs::read_dir("/proc/self/task").map(|d| d.count()).expect("/proc/self/task")
}

#[test]
fn a_search_thread_multiplies_without_an_openmp_team() {
    // OpenMP keeps its thread count per thread, and a search's rayon workers never set it: on
    // a machine with more than one core, a product at the search's shape would start a team.
    let (m, d) = (512, 256);
    let rows: Vec<f16> = (0..BLOCK * d).map(|i| f16::from_f32(((i * 7919) % 201) as f32 / 100.0 - 1.0)).collect();
    let norms: Vec<f32> = rows.chunks_exact(d).map(|r| r.iter().map(|x| x.to_f32() * x.to_f32()).sum()).collect();
    let queries: Vec<f32> = (0..m * d).map(|i| ((i * 104_729) % 199) as f32 / 99.0 - 1.0).collect();
    let bf16 = TorchBf16::new();
    let (before, after) = std::thread::spawn(move || {
        let before = threads();
        let mut block = bf16.prepare(&queries, d);
        let (mut rb, mut re) = (vec![0f32; BLOCK], vec![0f32; BLOCK]);
        for _ in 0..3 {
            block.score(&rows, &norms, &mut rb, &mut re);
        }
        (before, threads())
    })
    .join()
    .unwrap();
    assert_eq!(after, before, "scoring a block on a search thread started {} more threads", after - before);
}
