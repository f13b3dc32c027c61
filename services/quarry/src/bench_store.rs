//! `quarry bench store`: random-access read throughput of a store, printed beside its limits
//! measured in the same run on the same records: a plain memcpy of the same bytes from the map,
//! and decode-only of the same payloads already in memory.

use std::time::Instant;

use anyhow::{ensure, Context, Result};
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
    let cold = if args.cold { Some(cold_reads(&store, &ids, &pool)?) } else { None };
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
    if let Some(c) = &cold {
        println!(
            "  cold page cache: {:.0} of {:.0} MB of images.bin resident before the run; each round evicts it first",
            c.resident_before as f64 / 1e6,
            c.file_bytes as f64 / 1e6
        );
        for (name, secs) in [
            ("cold: read + check + decode (page faults one by one)", c.faults),
            ("cold: read-ahead of each tuple's 25, then the same", c.ahead),
        ] {
            let f = Figure { name, secs, records: ids.len(), bytes };
            println!("  {:<50} {:>12.0} {:>10.1}", f.name, f.rate(), f.mbps());
        }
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
    if let Some(c) = &cold {
        println!(
            "    cold / warm read+check+decode     = {:.3}  (1.0 = the disk costs nothing)",
            read_decode.secs / c.faults
        );
        println!("    cold with read-ahead / cold       = {:.3}  (above 1.0: read-ahead helps)", c.faults / c.ahead);
    }
    if codec == Codec::RawZstd {
        println!("    (raw-zstd: decoding is a copy, so the memcpy limit is the relevant one)");
    }
    Ok(())
}

/// Images per tuple in the paper's layout (anchor, 12 positives, 12 negatives): the records a
/// decoder knows it will read together.
const TUPLE_IMAGES: usize = 25;

/// Cold-cache read + check + decode times, best of three rounds each.
struct Cold {
    resident_before: u64,
    file_bytes: u64,
    /// Seconds with page faults as they come.
    faults: f64,
    /// Seconds with each tuple's records asked for ahead ([`quarry_store::Store::will_need`]).
    ahead: f64,
}

/// Reads and decodes `ids` after evicting the store's pages, tuple by tuple on every thread,
/// with and without read-ahead; the two are interleaved over three rounds.
fn cold_reads(store: &quarry_store::Store, ids: &[u64], pool: &rayon::ThreadPool) -> Result<Cold> {
    let resident_before = store.resident_bytes();
    let file_bytes = store.manifest().images_len;
    let mut best = [f64::INFINITY; 2];
    for _ in 0..3 {
        for (c, ahead) in [false, true].into_iter().enumerate() {
            store.evict().with_context(|| format!("evicting {} from the page cache", store.dir().display()))?;
            let t = Instant::now();
            pool.install(|| {
                ids.par_chunks(TUPLE_IMAGES).try_for_each(|tuple| {
                    if ahead {
                        store.will_need(tuple.iter().copied());
                    }
                    for &id in tuple {
                        // Allocated per image, as the warm row does: the two differ only in the page cache.
                        let e = store.entry(id)?;
                        let mut img = RgbImage::new(e.width as u32, e.height as u32);
                        store.decode_into(id, &mut img)?;
                        std::hint::black_box(&img);
                    }
                    Ok::<_, quarry_store::RecordError>(())
                })
            })?;
            best[c] = best[c].min(t.elapsed().as_secs_f64());
        }
    }
    Ok(Cold { resident_before, file_bytes, faults: best[0], ahead: best[1] })
}
