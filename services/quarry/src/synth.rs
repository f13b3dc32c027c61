//! `quarry synth`: render the synthetic world into a store.

use std::time::Instant;

use anyhow::{Context, Result};

use quarry_store::BuildOptions;
use quarry_world::{render::Camera, Preset, World, WorldConfig};

use crate::cli::{PresetArg, SynthArgs};

fn images_of(args: &SynthArgs) -> u64 {
    args.images.unwrap_or(
        match args.preset {
            PresetArg::Tiny => Preset::Tiny,
            PresetArg::Small => Preset::Small,
            PresetArg::Full => Preset::Full,
        }
        .images(),
    )
}

/// The provenance string a build with these arguments records in its manifest.
pub fn source_of(args: &SynthArgs) -> String {
    format!(
        "quarry synth --seed {} --images {} --width {} --codec {:?} --quality {}{}",
        args.seed,
        images_of(args),
        args.width,
        args.encode.codec,
        args.encode.quality,
        if args.metadata_only { " --metadata-only" } else { "" }
    )
}

/// The world a store was built from, read back from the provenance [`source_of`] recorded in
/// its manifest; `None` for a store `quarry synth` did not build.
pub fn world_of(source: &str) -> Option<WorldConfig> {
    let args: Vec<&str> = source.strip_prefix("quarry synth ")?.split_whitespace().collect();
    let value = |flag: &str| args.iter().position(|a| *a == flag).and_then(|i| args.get(i + 1)?.parse::<u64>().ok());
    let (seed, images, width) = (value("--seed")?, value("--images")?, value("--width")? as u32);
    let mut config = WorldConfig::new(seed, images);
    config.camera = Camera { width, height: width * 3 / 4, ..Camera::default() };
    Some(config)
}

/// Builds the world and writes the store, reporting size and speed.
pub fn run(args: &SynthArgs) -> Result<()> {
    let images = images_of(args);
    anyhow::ensure!(images >= 100, "--images must be at least 100 (got {images})");
    anyhow::ensure!((32..=4096).contains(&args.width), "--width must be within 32..=4096");
    let config = world_of(&source_of(args)).context("reading back the world's settings")?;
    let t0 = Instant::now();
    let world = World::generate(config);
    let enc = crate::encode_options(&args.encode);
    tracing::info!(
        images = world.poses.len(),
        traversals = world.traversals.len(),
        route_m = world.route_length() as u64,
        town_m = world.town.size() as u64,
        "world generated in {:.2}s",
        t0.elapsed().as_secs_f64()
    );
    let opts = BuildOptions { encode: enc, metadata_only: args.metadata_only, source: source_of(args) };
    let pb = crate::progress::bar(world.poses.len() as u64, "rendering");
    let t1 = Instant::now();
    let (manifest, resumed_from) = world
        .write_store(&args.out, opts, args.encode.resume, &|done, _| pb.set_position(done))
        .with_context(|| format!("writing synthetic store {}", args.out.display()))?;
    pb.finish_and_clear();
    let secs = t1.elapsed().as_secs_f64();
    let written = manifest.image_count - resumed_from;
    let threads = rayon::current_num_threads();
    let bytes = manifest.images_len + manifest.index_len;
    println!(
        "wrote {} ({} images, {} traversals, {} conditions){}",
        args.out.display(),
        manifest.image_count,
        manifest.sequences.len(),
        manifest.conditions.len(),
        if resumed_from > 0 { format!(", resumed after {resumed_from}") } else { String::new() }
    );
    println!(
        "  build: {written} images in {secs:.1}s = {:.0} images/s on {threads} threads ({:.0} images/s per core)",
        written as f64 / secs,
        written as f64 / secs / threads as f64
    );
    println!(
        "  size: {:.1} MiB, {:.0} bytes/image (codec {}); at 1M images: {:.1} GiB",
        bytes as f64 / 1048576.0,
        bytes as f64 / manifest.image_count as f64,
        manifest.codec.name(),
        bytes as f64 / manifest.image_count as f64 * 1e6 / 1073741824.0
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_synth_stores_world_is_read_back_from_its_manifest_and_no_other_stores_is() {
        let c = world_of("quarry synth --seed 5 --images 50000 --width 240 --codec Jpeg --quality 90").unwrap();
        assert_eq!((c.seed, c.images, c.camera.width, c.camera.height), (5, 50000, 240, 180));
        assert!(world_of("quarry store import cold --dir /data/cold").is_none());
        assert!(world_of("quarry synth --seed x --images 50000 --width 240").is_none(), "a bad number");
    }
}
