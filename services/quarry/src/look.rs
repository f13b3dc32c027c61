//! `quarry look`: what a network sees of each condition. For places of the test region it finds
//! the same place under every condition and measures how much of the place survives each stage
//! of the small CNN: the image at the network's resolution, after per-image standardisation,
//! after the first conv and its rectification (|·| for the small CNN), and the descriptor. The
//! figure per stage is the correlation of a condition's view with the reference (overcast) view
//! of the same place, against its correlation with the reference view of another place: their
//! gap is the place signal the network can learn from, and the descriptor's top-1 among the
//! places tells whether the network would find the place. Rows for the reference condition's
//! views from other traversals with one of rain's image-space effects added (its sensor noise,
//! its streaks, the decoders' fog at two densities, three together) show which of them a
//! network is sensitive to; with `--counterfactual`, a condition's views re-rendered with one
//! part of their look at a time from the reference condition's show which part of the look it
//! loses the place to. A sheet shows the three input stages for a few places, one row per
//! condition.

use std::path::Path;

use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use tch::{Device, Kind, Tensor};

use crate::cli::LookArgs;
use crate::eval_cmd::Whitening;
use quarry_store::{IndexEntry, Split, Store};
use quarry_trainer::{Arch, Network};

/// The three stages measured, in order.
const STAGES: [&str; 4] = ["image", "standardised", "first layer", "descriptor"];
/// A condition's view must lie this close to the reference view to count as the same place.
const SAME_PLACE_M: f64 = 5.0;
/// Train images the descriptor's whitening is fitted on.
const PCA_IMAGES: usize = 2000;
/// Places on the sheet.
const SHEET_PLACES: usize = 4;
/// Rain's sensor noise in the renderer (0.03 of full scale) over overcast's (0.012), in u8
/// levels: the noise a rain image has beyond an overcast one.
const RAIN_NOISE: f32 = 7.0;
/// Rain's streaks in the renderer: count, length (px at 240 × 180), blend toward light grey.
const RAIN_STREAKS: (usize, usize, f32) = (180, 8, 0.35);

/// One of rain's image-space effects, added to a view.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Effect {
    Noise,
    Streaks,
    Fog,
    /// The decoders' fog at three times its optical depth (`[decoders] fog_density = 3`).
    DenseFog,
}

/// The perturbed rows: each a set of effects, named.
const PERTURBED: [(&str, &[Effect]); 5] = [
    ("+ rain noise", &[Effect::Noise]),
    ("+ rain streaks", &[Effect::Streaks]),
    ("+ fog", &[Effect::Fog]),
    ("+ fog, density 3", &[Effect::DenseFog]),
    ("+ noise, streaks, fog", &[Effect::Noise, Effect::Streaks, Effect::Fog]),
];

/// Adds `effects` to an RGB image of `w` × `h`, seeded by `seed` (deterministic): Gaussian noise
/// of [`RAIN_NOISE`] levels, [`RAIN_STREAKS`] as the renderer draws them, the decoders' fog.
fn perturb(px: &mut [u8], w: usize, h: usize, effects: &[Effect], seed: u64) {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    for e in effects {
        match e {
            Effect::Noise => px.iter_mut().for_each(|v| {
                // A sum of four uniforms: near-Gaussian, unit variance after scaling.
                let g: f32 = (0..4).map(|_| rng.random::<f32>()).sum::<f32>() - 2.0;
                *v = (*v as f32 + g * RAIN_NOISE * 3f32.sqrt()).round().clamp(0.0, 255.0) as u8;
            }),
            Effect::Streaks => {
                let (count, len, blend) = RAIN_STREAKS;
                for _ in 0..count {
                    let (x0, y0) = (rng.random_range(0..w), rng.random_range(0..h));
                    for t in 0..len {
                        let (x, y) = (x0 + t / 3, y0 + t);
                        if x < w && y < h {
                            for (c, g) in px[(y * w + x) * 3..(y * w + x) * 3 + 3].iter_mut().zip([204.0, 209.0, 219.0])
                            {
                                *c = (*c as f32 + (g - *c as f32) * blend) as u8;
                            }
                        }
                    }
                }
            }
            Effect::Fog => quarry_decoder::fog(px, w, h, 1.0, 1.0, seed, 0),
            Effect::DenseFog => quarry_decoder::fog(px, w, h, 1.0, 3.0, seed, 0),
        }
    }
}

/// Per condition: the same-place and other-place correlations of each stage.
#[derive(Debug, serde::Serialize)]
pub struct ConditionLook {
    /// Condition name.
    pub condition: String,
    /// Places found under this condition.
    pub places: usize,
    /// Mean correlation with the same place's reference view, per stage.
    pub same: [f64; 4],
    /// Mean correlation with another place's reference view, per stage.
    pub other: [f64; 4],
    /// Share of views whose descriptor is nearest (inner product) to its own place's reference
    /// view among all the places' reference views.
    pub top1: f64,
}

/// For every place (a reference image), the image of condition `c` nearest to it within
/// [`SAME_PLACE_M`] and 30° of heading, from the test region (queries and held-out traversals).
fn views(store: &Store, places: &[&IndexEntry], c: u8) -> Vec<Option<u64>> {
    let cands: Vec<&IndexEntry> = store
        .entries()
        .iter()
        .filter(|e| e.condition == c && (e.split == Split::Query as u8 || e.split == Split::Test as u8))
        .collect();
    places
        .iter()
        .map(|p| {
            cands
                .iter()
                .filter(|e| crate::store_cmd::yaw_close(e.yaw, p.yaw, 30f64.to_radians()))
                .map(|e| (e, (e.easting - p.easting).hypot(e.northing - p.northing)))
                .filter(|(_, d)| *d <= SAME_PLACE_M)
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .map(|(e, _)| e.image_id)
        })
        .collect()
}

/// Images `ids` as one u8 (N, H, W, 3) tensor, each with `effects` added (seeded by its id).
fn batch(store: &Store, ids: &[u64], effects: &[Effect]) -> Result<Tensor> {
    let mut px = Vec::new();
    let (mut w, mut h) = (0, 0);
    for &id in ids {
        let mut img = store.decode(id).with_context(|| format!("decoding image {id} of {}", store.dir().display()))?;
        (w, h) = (img.width as i64, img.height as i64);
        perturb(&mut img.pixels, w as usize, h as usize, effects, id);
        px.extend_from_slice(&img.pixels);
    }
    Ok(Tensor::from_slice(&px).view([ids.len() as i64, h, w, 3]))
}

/// The stages of `images` (u8 NHWC), each flattened per image (N, ·), f32 on the CPU; the
/// descriptor PCA-whitened by `white` as `quarry eval` retrieves with it.
fn stages(net: &Network, images: &Tensor, white: &Whitening) -> [Tensor; 4] {
    tch::no_grad(|| {
        let x = images.to_device(net.device()).permute([0, 3, 1, 2]).to_kind(Kind::Float) / 255.0;
        // A true mean (tch's `avg_pool2d_default` sums: the network's standardisation hides that).
        let image = x.avg_pool2d([4, 4], [4, 4], [0, 0], false, true, None::<i64>);
        let standardised = net.preprocess(images);
        let first = net.first_layer(&standardised);
        // On the CPU first: the whitening was fitted there.
        let descriptor = white.apply(&net.forward_preprocessed(&standardised).to_device(Device::Cpu));
        [image, standardised, first, descriptor].map(|t| t.to_device(Device::Cpu).flatten(1, -1))
    })
}

/// Pearson correlation of the rows of `a` and `b` (N, D): (N,).
fn row_corr(a: &Tensor, b: &Tensor) -> Tensor {
    let center = |x: &Tensor| x - x.mean_dim(1i64, true, Kind::Float);
    let (a, b) = (center(a), center(b));
    let num = (&a * &b).sum_dim_intlist(1i64, false, Kind::Float);
    let den = (a.square().sum_dim_intlist(1i64, false, Kind::Float)
        * b.square().sum_dim_intlist(1i64, false, Kind::Float))
    .sqrt()
    .clamp_min(1e-12);
    num / den
}

/// The figures of views `st` (stages of the views of places `found[k].0`) against the places'
/// reference stages `refs`.
fn measure(name: String, found: &[(usize, u64)], st: &[Tensor; 4], refs: &[Tensor; 4]) -> ConditionLook {
    let places = refs[0].size()[0] as usize;
    let same_idx = Tensor::from_slice(&found.iter().map(|f| f.0 as i64).collect::<Vec<_>>());
    // Another place: half the route away, so never within the positive radius.
    let other_idx = Tensor::from_slice(&found.iter().map(|f| ((f.0 + places / 2) % places) as i64).collect::<Vec<_>>());
    let mut look = ConditionLook { condition: name, places: found.len(), same: [0.0; 4], other: [0.0; 4], top1: 0.0 };
    for s in 0..STAGES.len() {
        look.same[s] = row_corr(&st[s], &refs[s].index_select(0, &same_idx)).mean(Kind::Float).double_value(&[]);
        look.other[s] = row_corr(&st[s], &refs[s].index_select(0, &other_idx)).mean(Kind::Float).double_value(&[]);
    }
    let nearest = st[3].matmul(&refs[3].transpose(0, 1)).argmax(1, false);
    look.top1 = nearest.eq_tensor(&same_idx).to_kind(Kind::Float).mean(Kind::Float).double_value(&[]);
    look
}

/// A stage of one image as an RGB tile of `w` × `h` (a 3-channel stage shown in colour, scaled to
/// ±2.5 standard deviations; a many-channel one as the mean over channels, scaled to its max).
fn tile(stage: &Tensor, (h, w): (i64, i64), kind: usize) -> image::RgbImage {
    let t = stage.view([-1, h, w]);
    let rgb: Tensor = match kind {
        0 => t.clamp(0.0, 1.0) * 255.0,
        1 => ((t / 2.5).clamp(-1.0, 1.0) + 1.0) * 127.5,
        _ => {
            let m = t.mean_dim(0i64, true, Kind::Float);
            let m = &m / m.max().clamp_min(1e-12) * 255.0;
            m.expand([3, h, w], false)
        }
    };
    let v = Vec::<f32>::try_from(rgb.permute([1, 2, 0]).contiguous().flatten(0, -1)).unwrap_or_default();
    let mut img = image::RgbImage::new(w as u32, h as u32);
    for (i, px) in v.chunks_exact(3).enumerate() {
        img.put_pixel(i as u32 % w as u32, i as u32 / w as u32, image::Rgb([px[0] as u8, px[1] as u8, px[2] as u8]));
    }
    img
}

/// Runs `quarry look`.
pub fn run(args: &LookArgs) -> Result<()> {
    let store = crate::open_store(&args.store)?;
    let device = quarry_trainer::device::choose(&args.device).map_err(anyhow::Error::msg)?;
    tch::set_num_threads(args.threads.max(1));
    let (net, what) = match &args.checkpoint {
        Some(p) => {
            let crate::eval_cmd::Loaded { net, step, .. } = crate::eval_cmd::load_checkpoint(p, device)?;
            if !matches!(net.arch, Arch::Small | Arch::SmallRelu) {
                bail!(
                    "{}: quarry look shows the small CNN's stages; this checkpoint is {}",
                    p.display(),
                    net.arch.name()
                );
            }
            (net, format!("checkpoint {} (step {step})", p.display()))
        }
        None => {
            tch::manual_seed(args.seed as i64);
            (Network::new(Arch::Small, device), format!("the untrained small network (seed {})", args.seed))
        }
    };
    let entries = store.entries();
    let refs: Vec<&IndexEntry> = entries.iter().filter(|e| e.split == Split::Reference as u8).collect();
    if refs.len() < 2 {
        bail!("{} has no reference traversal to compare conditions against", args.store.display());
    }
    let step = (refs.len() as f64 / args.places.max(2) as f64).max(1.0);
    let places: Vec<&IndexEntry> =
        (0..refs.len().min(args.places.max(2))).map(|k| refs[(k as f64 * step) as usize]).collect();
    let ref_cond = places[0].condition;
    let mut conds: Vec<u8> = entries.iter().map(|e| e.condition).collect();
    conds.sort_unstable();
    conds.dedup();
    conds.retain(|&c| c != ref_cond);
    conds.insert(0, ref_cond);

    let ref_ids: Vec<u64> = places.iter().map(|p| p.image_id).collect();
    // The descriptor whitened as `quarry eval` does (256 components fitted on train images):
    // raw NetVLAD descriptors share a large common part that hides the places' differences.
    let pca = crate::eval_cmd::pca_ids(&store, PCA_IMAGES);
    let pca_desc: Vec<Tensor> = pca
        .chunks(256)
        .map(|ids| {
            let images = batch(&store, ids, &[])?;
            Ok(tch::no_grad(|| net.forward(&images).to_device(Device::Cpu)))
        })
        .collect::<Result<_>>()?;
    let white = Whitening::fit(&Tensor::cat(&pca_desc, 0), 256)?;
    let stages_of = |images: &Tensor| stages(&net, images, &white);
    let ref_stages = stages_of(&batch(&store, &ref_ids, &[])?);
    let mut looks = Vec::new();
    let mut sheet_rows = Vec::new();
    for &c in &conds {
        let found: Vec<(usize, u64)> = match c == ref_cond {
            true => ref_ids.iter().copied().enumerate().collect(),
            false => views(&store, &places, c).into_iter().enumerate().filter_map(|(k, v)| Some((k, v?))).collect(),
        };
        let name = store.condition_name(c).to_string();
        if found.is_empty() {
            println!("  {name}: no view within {SAME_PLACE_M} m of any reference place");
            continue;
        }
        let ids: Vec<u64> = found.iter().map(|f| f.1).collect();
        let st = stages_of(&batch(&store, &ids, &[])?);
        looks.push(measure(name, &found, &st, &ref_stages));
        // The sheet's places: evenly among the reference places, where this condition has a view.
        // Only those images' stages are kept, copied out (all of them, at 300 places, are ~100 MB
        // a condition).
        let shown = (0..SHEET_PLACES).map(|k| (2 * k + 1) * places.len() / (2 * SHEET_PLACES));
        sheet_rows.push(
            shown
                .map(|p| found.iter().position(|f| f.0 == p).map(|i| [0, 1, 2].map(|s| st[s].get(i as i64).copy())))
                .collect(),
        );
    }

    // The reference condition seen by other traversals, without and with each of rain's effects.
    let ref_name = store.condition_name(ref_cond).to_string();
    let found: Vec<(usize, u64)> =
        views(&store, &places, ref_cond).into_iter().enumerate().filter_map(|(k, v)| Some((k, v?))).collect();
    let mut perturbed = Vec::new();
    if !found.is_empty() {
        let ids: Vec<u64> = found.iter().map(|f| f.1).collect();
        let st = stages_of(&batch(&store, &ids, &[])?);
        perturbed.push(measure(format!("{ref_name} (other traversals)"), &found, &st, &ref_stages));
        for (suffix, effects) in PERTURBED {
            let st = stages_of(&batch(&store, &ids, effects)?);
            perturbed.push(measure(format!("{ref_name} {suffix}"), &found, &st, &ref_stages));
        }
    }
    let counterfactual = match &args.counterfactual {
        Some(name) => counterfactuals(&store, &places, name, ref_cond, &stages_of, &ref_stages)?,
        None => Vec::new(),
    };

    println!("What {what} sees of each condition, on {} places of {}:", places.len(), args.store.display());
    println!(
        "correlation with the reference ({}) view of the same place / of another place, and their gap",
        store.condition_name(ref_cond)
    );
    println!("and the share of views whose descriptor is nearest to their own place's reference view");
    print!("{:<30} {:>6}", "condition", "places");
    for s in STAGES {
        print!("  {:>24}", s);
    }
    println!("  {:>5}", "top-1");
    for l in looks.iter().chain(&perturbed).chain(&counterfactual) {
        print!("{:<30} {:>6}", l.condition, l.places);
        for s in 0..STAGES.len() {
            print!("  {:>24}", format!("{:.3} / {:.3}  {:+.3}", l.same[s], l.other[s], l.same[s] - l.other[s]));
        }
        println!("  {:>5.1}", 100.0 * l.top1);
    }
    if let Some(out) = &args.out {
        // The small CNN's input: a quarter of the store's resolution.
        let hw = (places[0].height as i64 / 4, places[0].width as i64 / 4);
        write_sheet(&sheet_rows, hw, out)?;
        println!(
            "wrote {}: one row per condition ({}), {SHEET_PLACES} places, each as image | standardised | first layer",
            out.display(),
            looks.iter().map(|l| l.condition.as_str()).collect::<Vec<_>>().join(", ")
        );
    }
    if let Some(json) = &args.json {
        let body = serde_json::json!({
            "network": what,
            "stages": STAGES,
            "conditions": looks,
            "perturbed": perturbed,
            "counterfactual": counterfactual,
        });
        quarry_store::writer::write_atomic(json, serde_json::to_string_pretty(&body)?.as_bytes())?;
        println!("wrote {}", json.display());
    }
    Ok(())
}

/// The views of condition `name` re-rendered with each part of their look (then all of them)
/// taken from the reference condition's, measured like the stored views.
fn counterfactuals(
    store: &Store,
    places: &[&IndexEntry],
    name: &str,
    ref_cond: u8,
    stages_of: &dyn Fn(&Tensor) -> [Tensor; 4],
    ref_stages: &[Tensor; 4],
) -> Result<Vec<ConditionLook>> {
    use quarry_world::{render::LookPart, Condition, World};
    let by_name = |n: &str| Condition::ALL.into_iter().find(|c| c.name() == n);
    by_name(name).with_context(|| {
        format!(
            "--counterfactual {name}: not a condition of the synthetic world ({})",
            World::condition_names().join(", ")
        )
    })?;
    let from = by_name(store.condition_name(ref_cond))
        .context("the store's reference condition is not one of the synthetic world's")?;
    let c = store
        .manifest()
        .conditions
        .iter()
        .position(|n| n == name)
        .with_context(|| format!("--counterfactual {name}: {} has no {name} images", store.dir().display()))?
        as u8;
    let config = crate::synth::world_of(&store.manifest().source).with_context(|| {
        format!(
            "--counterfactual re-renders the store's world, but {} was not built by quarry synth (source: {})",
            store.dir().display(),
            store.manifest().source
        )
    })?;
    let world = World::generate(config);
    if world.poses.len() != store.entries().len() {
        bail!(
            "the regenerated world has {} images, the store {}: it was built by another version of quarry synth",
            world.poses.len(),
            store.entries().len()
        );
    }
    let found: Vec<(usize, u64)> =
        views(store, places, c).into_iter().enumerate().filter_map(|(k, v)| Some((k, v?))).collect();
    if found.is_empty() {
        bail!("no {name} view within {SAME_PLACE_M} m of any reference place");
    }
    let render = |parts: &[LookPart]| -> Tensor {
        let px: Vec<u8> = found
            .par_iter()
            .flat_map_iter(|f| world.render_swapped(&world.poses[f.1 as usize], from, parts).pixels)
            .collect();
        let cam = &world.config.camera;
        Tensor::from_slice(&px).view([found.len() as i64, cam.height as i64, cam.width as i64, 3])
    };
    // The regenerated views must be the stored ones (up to the codec's loss).
    let plain = render(&[]);
    let stored = batch(store, &found.iter().map(|f| f.1).collect::<Vec<_>>(), &[])?;
    let diff = (plain.to_kind(Kind::Float) - stored.to_kind(Kind::Float)).abs().mean(Kind::Float).double_value(&[]);
    if diff > 4.0 {
        bail!(
            "the regenerated {name} views differ from the stored ones by {diff:.1} levels on average: \
             {} was not built from this world",
            store.dir().display()
        );
    }
    let mut rows = vec![measure(format!("{name} (re-rendered)"), &found, &stages_of(&plain), ref_stages)];
    for part in LookPart::ALL {
        let st = stages_of(&render(&[part]));
        rows.push(measure(format!("{name}, {}'s {}", from.name(), part.name()), &found, &st, ref_stages));
    }
    let st = stages_of(&render(&LookPart::ALL));
    rows.push(measure(format!("{name}, all {}'s", from.name()), &found, &st, ref_stages));
    Ok(rows)
}

/// A sheet row: per shown place the three image-shaped stages of its view (None: no view).
type SheetRow = Vec<Option<[Tensor; 3]>>;

/// The sheet: per condition a row, per place the image-shaped stages side by side, each
/// `(h, w)` (3 channels for the images, C for the first layer), shown twice their size.
fn write_sheet(rows: &[SheetRow], (h, w): (i64, i64), out: &Path) -> Result<()> {
    let scale = 2u32;
    let (tw, th) = (w as u32 * scale, h as u32 * scale);
    let gap = 4u32;
    let width = SHEET_PLACES as u32 * (3 * tw + gap);
    let mut sheet = image::RgbImage::from_pixel(width, th * rows.len() as u32, image::Rgb([255, 255, 255]));
    for (r, shown) in rows.iter().enumerate() {
        for (k, st) in shown.iter().enumerate() {
            let Some(st) = st else { continue };
            for (s, stage) in st.iter().enumerate() {
                let t = tile(stage, (h, w), s);
                let big = image::imageops::resize(&t, tw, th, image::imageops::FilterType::Nearest);
                image::imageops::replace(
                    &mut sheet,
                    &big,
                    (k as u32 * (3 * tw + gap) + s as u32 * tw) as i64,
                    (r as u32 * th) as i64,
                );
            }
        }
    }
    let mut png = Vec::new();
    sheet.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).context("encoding the sheet")?;
    Ok(quarry_store::writer::write_atomic(out, &png)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_effect_changes_a_view_deterministically_and_none_leaves_it_alone() {
        let (w, h) = (48, 36);
        let base: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 200) as u8 + 20).collect();
        let mut none = base.clone();
        perturb(&mut none, w, h, &[], 3);
        assert_eq!(none, base);
        for (name, effects) in PERTURBED {
            let (mut a, mut b) = (base.clone(), base.clone());
            perturb(&mut a, w, h, effects, 3);
            perturb(&mut b, w, h, effects, 3);
            assert_eq!(a, b, "{name}: same seed, same image");
            let changed = a.iter().zip(&base).filter(|(x, y)| x != y).count();
            assert!(changed > w * h / 20, "{name}: {changed} values changed");
        }
        // The noise is rain's: its standard deviation about RAIN_NOISE levels.
        let flat = vec![128u8; w * h * 3];
        let mut n = flat.clone();
        perturb(&mut n, w, h, &[Effect::Noise], 9);
        let var = n.iter().map(|&v| (v as f32 - 128.0).powi(2)).sum::<f32>() / n.len() as f32;
        assert!((var.sqrt() - RAIN_NOISE).abs() < 0.5, "noise sd {}", var.sqrt());
    }

    #[test]
    fn row_correlation_is_one_for_a_scaled_copy_and_minus_one_for_a_negated_one() {
        let a = Tensor::from_slice(&[1.0f32, 2.0, 4.0, 0.0, 3.0, 1.0]).view([2, 3]);
        let b = &a * 3.0 + 1.0;
        let c = Vec::<f32>::try_from(row_corr(&a, &b)).unwrap();
        assert!(c.iter().all(|&x| (x - 1.0).abs() < 1e-5), "{c:?}");
        let c = Vec::<f32>::try_from(row_corr(&a, &(-&a))).unwrap();
        assert!(c.iter().all(|&x| (x + 1.0).abs() < 1e-5), "{c:?}");
    }
}
