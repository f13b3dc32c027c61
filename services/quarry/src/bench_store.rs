//! `quarry bench store`: random-access read throughput of a store, printed beside its limits
//! measured in the same run on the same records: a plain memcpy of the same bytes from the map,
//! and decode-only of the same payloads already in memory.

use std::time::Instant;

use anyhow::{ensure, Result};
use rand::{Rng, SeedableRng};
use rayon::prelude::*;

use quarry_store::{codec, Codec, RgbImage};

use crate::cli::BenchStoreArgs;

struct Figure {
    name: &'static str,
    secs: f64,
    records: usize,
    bytes: u64,
}

impl Figure {
    fn rate(&self) -> f64 {
        self.records as f64 / self.secs
    }
    fn mbps(&self) -> f64 {
        self.bytes as f64 / self.secs / 1e6
    }
}

/// One measured operation on (image id, position in the read list).
type Case<'a> = dyn Fn(u64, usize) + Sync + 'a;

/// Runs the benchmark and prints the table.
pub fn run(args: &BenchStoreArgs) -> Result<()> {
    let store = crate::open_store(&args.store)?;
    ensure!(!store.manifest().metadata_only, "{} is metadata-only: nothing to read", args.store.display());
    ensure!(!store.is_empty(), "{} is empty", args.store.display());
    let pool = rayon::ThreadPoolBuilder::new().num_threads(args.threads.unwrap_or(0)).build()?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed);
    let ids: Vec<u64> = (0..args.reads).map(|_| rng.random_range(0..store.len() as u64)).collect();
    let codec = store.manifest().codec;
    let bytes: u64 = ids.iter().map(|&id| store.entries()[id as usize].len as u64).sum();
    let threads = pool.current_num_threads();
    // Warm the page cache so every figure measures the same memory-resident bytes.
    ids.par_iter().for_each(|&id| {
        let _ = store.payload(id);
    });
    let in_memory: Vec<Vec<u8>> =
        ids.iter().map(|&id| store.payload(id).map(<[u8]>::to_vec)).collect::<Result<_, _>>()?;
    let memcpy = |id: u64, _: usize| {
        let p = store.payload_unchecked(id);
        let mut v = vec![0u8; p.len()];
        v.copy_from_slice(p);
        std::hint::black_box(&v);
    };
    let checked = |id: u64, _: usize| {
        std::hint::black_box(store.payload(id).expect("corrupt record in benchmark store"));
    };
    let read_decode = |id: u64, _: usize| {
        let e = &store.entries()[id as usize];
        let mut img = RgbImage::new(e.width as u32, e.height as u32);
        store.decode_into(id, &mut img).expect("corrupt record in benchmark store");
        std::hint::black_box(&img);
    };
    let decode_only = |id: u64, k: usize| {
        let e = &store.entries()[id as usize];
        let mut img = RgbImage::new(e.width as u32, e.height as u32);
        codec::decode_into(codec, &in_memory[k], &mut img).expect("decodes");
        std::hint::black_box(&img);
    };
    let cases: [(&'static str, &Case); 4] = [
        ("memcpy of the payload bytes from the map (limit)", &memcpy),
        ("read + header/CRC32C check", &checked),
        ("read + check + decode (quarry)", &read_decode),
        ("decode-only of in-memory bytes (limit)", &decode_only),
    ];
    // The VM's speed drifts: interleave the cases over three rounds and keep each one's best.
    let mut best = [f64::INFINITY; 4];
    for _ in 0..3 {
        for (c, (_, f)) in cases.iter().enumerate() {
            let t = Instant::now();
            pool.install(|| ids.par_iter().enumerate().for_each(|(k, &id)| f(id, k)));
            best[c] = best[c].min(t.elapsed().as_secs_f64());
        }
    }
    let figs: Vec<Figure> =
        cases.iter().zip(best).map(|((name, _), secs)| Figure { name, secs, records: ids.len(), bytes }).collect();
    let [memcpy, checked, read_decode, decode_only] = [&figs[0], &figs[1], &figs[2], &figs[3]];
    let e0 = store.entries()[0];
    println!(
        "bench store: {} — {} random reads of {} images, codec {}, {}x{}, mean payload {:.0} B, {threads} threads (best of 3 interleaved rounds)",
        args.store.display(),
        ids.len(),
        store.len(),
        codec.name(),
        e0.width,
        e0.height,
        bytes as f64 / ids.len() as f64
    );
    println!("  {:<50} {:>12} {:>10}", "measurement", "records/s", "MB/s");
    for f in [memcpy, checked, read_decode, decode_only] {
        println!("  {:<50} {:>12.0} {:>10.1}", f.name, f.rate(), f.mbps());
    }
    println!("  ratios:");
    println!(
        "    read+check+decode / decode-only  = {:.3}  (1.0 = the store adds nothing to decoding)",
        read_decode.rate() / decode_only.rate()
    );
    println!(
        "    read+check / memcpy               = {:.3}  (CRC32C cost against a plain copy)",
        checked.rate() / memcpy.rate()
    );
    println!("    read+check+decode / memcpy        = {:.4}", read_decode.rate() / memcpy.rate());
    if codec == Codec::RawZstd {
        println!("    (raw-zstd: decoding is a copy, so the memcpy limit is the relevant one)");
    }
    Ok(())
}
