//! `quarry look`: what a network sees of each condition. For places of the test region it finds
//! the same place under every condition and measures how much of the place survives each stage
//! of the small CNN: the image at the network's resolution, after per-image standardisation,
//! after the first conv and its rectification (|·| for the small CNN), and the descriptor. The
//! figure per stage is the correlation of a condition's view with the reference (overcast) view
//! of the same place, against its correlation with the reference view of another place: their
//! gap is the place signal the network can learn from. A sheet shows the three stages for a few
//! places, one row per condition.

use std::path::Path;

use anyhow::{bail, Context, Result};
use tch::{Device, Kind, Tensor};

use crate::cli::LookArgs;
use quarry_store::{IndexEntry, Split, Store};
use quarry_trainer::{Arch, Network};

/// The three stages measured, in order.
const STAGES: [&str; 4] = ["image", "standardised", "first layer", "descriptor"];
/// A condition's view must lie this close to the reference view to count as the same place.
const SAME_PLACE_M: f64 = 5.0;
/// Places on the sheet.
const SHEET_PLACES: usize = 4;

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

/// Images `ids` as one u8 (N, H, W, 3) tensor.
fn batch(store: &Store, ids: &[u64]) -> Result<Tensor> {
    let mut px = Vec::new();
    let (mut w, mut h) = (0, 0);
    for &id in ids {
        let img = store.decode(id).with_context(|| format!("decoding image {id} of {}", store.dir().display()))?;
        (w, h) = (img.width as i64, img.height as i64);
        px.extend_from_slice(&img.pixels);
    }
    Ok(Tensor::from_slice(&px).view([ids.len() as i64, h, w, 3]))
}

/// The stages of `images` (u8 NHWC), each flattened per image (N, ·), f32 on the CPU.
fn stages(net: &Network, images: &Tensor) -> [Tensor; 4] {
    tch::no_grad(|| {
        let x = images.to_device(net.device()).permute([0, 3, 1, 2]).to_kind(Kind::Float) / 255.0;
        // A true mean (tch's `avg_pool2d_default` sums: the network's standardisation hides that).
        let image = x.avg_pool2d([4, 4], [4, 4], [0, 0], false, true, None::<i64>);
        let standardised = net.preprocess(images);
        let first = net.first_layer(&standardised);
        let descriptor = net.forward_preprocessed(&standardised);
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
            let (net, step) = crate::eval_cmd::load_checkpoint(p, device)?;
            if net.arch != Arch::Small {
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
    let ref_stages = stages(&net, &batch(&store, &ref_ids)?);
    let half = places.len() / 2;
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
        let st = stages(&net, &batch(&store, &ids)?);
        let same_idx = Tensor::from_slice(&found.iter().map(|f| f.0 as i64).collect::<Vec<_>>());
        // Another place: half the route away, so never within the positive radius.
        let other_idx =
            Tensor::from_slice(&found.iter().map(|f| ((f.0 + half) % places.len()) as i64).collect::<Vec<_>>());
        let mut look = ConditionLook { condition: name, places: found.len(), same: [0.0; 4], other: [0.0; 4] };
        for s in 0..STAGES.len() {
            look.same[s] =
                row_corr(&st[s], &ref_stages[s].index_select(0, &same_idx)).mean(Kind::Float).double_value(&[]);
            look.other[s] =
                row_corr(&st[s], &ref_stages[s].index_select(0, &other_idx)).mean(Kind::Float).double_value(&[]);
        }
        looks.push(look);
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

    println!("What {what} sees of each condition, on {} places of {}:", places.len(), args.store.display());
    println!(
        "correlation with the reference ({}) view of the same place / of another place, and their gap",
        store.condition_name(ref_cond)
    );
    print!("{:<12} {:>6}", "condition", "places");
    for s in STAGES {
        print!("  {:>24}", s);
    }
    println!();
    for l in &looks {
        print!("{:<12} {:>6}", l.condition, l.places);
        for s in 0..STAGES.len() {
            print!("  {:>24}", format!("{:.3} / {:.3}  {:+.3}", l.same[s], l.other[s], l.same[s] - l.other[s]));
        }
        println!();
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
        let body = serde_json::json!({"network": what, "stages": STAGES, "conditions": looks});
        quarry_store::writer::write_atomic(json, serde_json::to_string_pretty(&body)?.as_bytes())?;
        println!("wrote {}", json.display());
    }
    Ok(())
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
    fn row_correlation_is_one_for_a_scaled_copy_and_minus_one_for_a_negated_one() {
        let a = Tensor::from_slice(&[1.0f32, 2.0, 4.0, 0.0, 3.0, 1.0]).view([2, 3]);
        let b = &a * 3.0 + 1.0;
        let c = Vec::<f32>::try_from(row_corr(&a, &b)).unwrap();
        assert!(c.iter().all(|&x| (x - 1.0).abs() < 1e-5), "{c:?}");
        let c = Vec::<f32>::try_from(row_corr(&a, &(-&a))).unwrap();
        assert!(c.iter().all(|&x| (x + 1.0).abs() < 1e-5), "{c:?}");
    }
}
