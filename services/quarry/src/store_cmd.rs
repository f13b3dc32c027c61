//! `quarry store inspect|verify|import`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use serde::Serialize;

use quarry_eval::{raw_pixel_descriptor, AccuracyTable, EvalSet};
use quarry_store::{codec, RgbImage, Split, Store};

use crate::cli::{ImportCommand, InspectArgs, VerifyArgs};

/// Most queries per condition in the raw-pixel baseline (a deterministic subsample beyond that).
const BASELINE_MAX_QUERIES: usize = 1500;
/// Column-name prefix of the same-condition control column of the baseline.
const SAME_PREFIX: &str = "same:";
/// Places (columns) on the contact sheet.
const SHEET_PLACES: usize = 6;

/// Figures printed by `inspect`, also written as JSON.
#[derive(Debug, Serialize)]
pub struct InspectReport {
    /// Images in the store.
    pub images: usize,
    /// Images per split name.
    pub per_split: BTreeMap<String, usize>,
    /// Images per condition name.
    pub per_condition: BTreeMap<String, usize>,
    /// (name, tags, images, median spacing in metres) per sequence.
    pub sequences: Vec<(String, String, usize, f64)>,
    /// [min easting, min northing, max easting, max northing].
    pub extent: [f64; 4],
    /// The raw-pixel retrieval table, when the store has references and queries with pixels.
    pub baseline: Option<AccuracyTable>,
}

/// Prints what a store holds, writes the contact sheet and runs the raw-pixel baseline.
pub fn inspect(args: &InspectArgs) -> Result<()> {
    let store = crate::open_store(&args.store)?;
    let m = store.manifest();
    let entries = store.entries();
    let mut per_split = BTreeMap::new();
    let mut per_condition = BTreeMap::new();
    let mut per_seq: Vec<Vec<usize>> = vec![Vec::new(); m.sequences.len()];
    let mut extent = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    for (i, e) in entries.iter().enumerate() {
        *per_split.entry(Split::from_u8(e.split).expect("checked on open").name().to_string()).or_insert(0) += 1;
        *per_condition.entry(store.condition_name(e.condition).to_string()).or_insert(0) += 1;
        per_seq[e.sequence as usize].push(i);
        extent =
            [extent[0].min(e.easting), extent[1].min(e.northing), extent[2].max(e.easting), extent[3].max(e.northing)];
    }
    let sequences: Vec<(String, String, usize, f64)> = m
        .sequences
        .iter()
        .zip(&per_seq)
        .map(|(s, ids)| {
            let mut gaps: Vec<f64> = ids
                .windows(2)
                .map(|w| {
                    let (a, b) = (&entries[w[0]], &entries[w[1]]);
                    ((a.easting - b.easting).powi(2) + (a.northing - b.northing).powi(2)).sqrt()
                })
                .collect();
            gaps.sort_by(f64::total_cmp);
            let median = gaps.get(gaps.len() / 2).copied().unwrap_or(0.0);
            (s.name.clone(), s.conditions.join(","), ids.len(), median)
        })
        .collect();
    println!(
        "store {} — {} images, codec {}, frame {} {}",
        args.store.display(),
        store.len(),
        m.codec.name(),
        m.frame.kind,
        m.frame.zone
    );
    println!("  source: {}", m.source);
    println!("  extent: easting {:.1}..{:.1}, northing {:.1}..{:.1} m", extent[0], extent[2], extent[1], extent[3]);
    println!("  per split:     {}", fmt_counts(&per_split));
    println!("  separation:    {}", separation(&store).0);
    println!("  per condition: {}", fmt_counts(&per_condition));
    println!("  {:<32} {:<22} {:>8} {:>10}", "sequence", "tags", "images", "spacing m");
    for (name, tags, n, sp) in &sequences {
        println!("  {name:<32} {tags:<22} {n:>8} {sp:>10.2}");
    }
    let mut baseline = None;
    if !m.metadata_only && !store.is_empty() {
        let sheet = args.sheet.clone().unwrap_or_else(|| sibling(&args.store, "-contact.png"));
        contact_sheet(&store, &sheet)?;
        println!("  contact sheet: {}", sheet.display());
        if !args.no_baseline {
            baseline = raw_pixel_baseline(&store)?;
            match &baseline {
                Some(t) => println!(
                    "\nraw-pixel baseline ({}x{} RGB, exact NN), top-1 within d:\n{t}",
                    quarry_eval::RAW_GRID.0,
                    quarry_eval::RAW_GRID.1
                ),
                None => println!("  (no reference + query images: raw-pixel baseline skipped)"),
            }
        }
    }
    if let Some(path) = &args.json {
        let report = InspectReport { images: store.len(), per_split, per_condition, sequences, extent, baseline };
        let text = serde_json::to_string_pretty(&report)?;
        quarry_store::writer::write_atomic(path, text.as_bytes())?;
    }
    Ok(())
}

fn fmt_counts(m: &BTreeMap<String, usize>) -> String {
    m.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
}

fn sibling(dir: &Path, suffix: &str) -> PathBuf {
    let mut name = dir.file_name().map(|n| n.to_os_string()).unwrap_or_else(|| "store".into());
    name.push(suffix);
    dir.with_file_name(name)
}

/// Whether headings `a` and `b` (radians) differ by less than `max`.
pub(crate) fn yaw_close(a: f64, b: f64, max: f64) -> bool {
    let d = (a - b).rem_euclid(std::f64::consts::TAU);
    d.min(std::f64::consts::TAU - d) < max
}

/// One row per condition, one column per place: the same places seen under every condition.
fn contact_sheet(store: &Store, path: &Path) -> Result<()> {
    let entries = store.entries();
    let conds: Vec<u8> = {
        let mut c: Vec<u8> = entries.iter().map(|e| e.condition).collect();
        c.sort();
        c.dedup();
        c
    };
    // Places: evenly spaced along the longest sequence.
    let seq = (0..store.manifest().sequences.len() as u32)
        .max_by_key(|&s| entries.iter().filter(|e| e.sequence == s).count())
        .unwrap_or(0);
    let along: Vec<&quarry_store::IndexEntry> = entries.iter().filter(|e| e.sequence == seq).collect();
    let places: Vec<&quarry_store::IndexEntry> =
        (0..SHEET_PLACES).map(|k| along[(k * 2 + 1) * along.len() / (2 * SHEET_PLACES)]).collect();
    let (tw, th) = (120u32, 90u32);
    let mut sheet = image::RgbImage::new(tw * SHEET_PLACES as u32, th * conds.len() as u32);
    for (r, &c) in conds.iter().enumerate() {
        for (k, p) in places.iter().enumerate() {
            let best = entries
                .iter()
                .filter(|e| e.condition == c && yaw_close(e.yaw, p.yaw, 30f64.to_radians()))
                .min_by(|a, b| {
                    let da = (a.easting - p.easting).powi(2) + (a.northing - p.northing).powi(2);
                    let db = (b.easting - p.easting).powi(2) + (b.northing - p.northing).powi(2);
                    da.total_cmp(&db)
                });
            let Some(e) = best else { continue };
            let Some(img) = store.decode_lenient(e.image_id) else {
                continue;
            };
            let small = codec::resize(&img, tw, th);
            for (i, px) in small.pixels.chunks_exact(3).enumerate() {
                let (x, y) = (i as u32 % tw, i as u32 / tw);
                sheet.put_pixel(k as u32 * tw + x, r as u32 * th + y, image::Rgb([px[0], px[1], px[2]]));
            }
        }
    }
    let tmp = path.with_extension("png.tmp");
    sheet.save_with_format(&tmp, image::ImageFormat::Png).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming into {}", path.display()))?;
    Ok(())
}

/// The smallest train-to-evaluation distance of `store` in words, and whether its evaluation
/// would report places trained on: a train image closer than [`SEPARATION_M`] (its own
/// negative radius where that is smaller, as for COLD) to an evaluated one, in a store that is
/// not a rendered world (whose regions are apart in true position, not in the measured
/// positions it holds).
pub fn separation(store: &Store) -> (String, bool) {
    let Some(s) = quarry_geo::separation(store) else {
        return ("no train image, or no test, query or reference image".into(), false);
    };
    let split = |id: u64| Split::from_u8(store.entries()[id as usize].split).map_or("?", |s| s.name());
    let mut line = format!(
        "nearest train image to a test/query/reference image {:.1} m (train {} to {} {})",
        s.metres,
        s.train_id,
        split(s.held_id),
        s.held_id
    );
    let limit = separation_limit(store);
    let synthetic = store.manifest().source.starts_with("quarry synth");
    if s.metres < limit && synthetic {
        line += &format!(
            " (the synthetic world keeps its regions {limit} m apart in true position; its measured \
             positions carry its GPS error of about a metre)"
        );
    } else if s.metres < limit {
        line += &format!(
            " — under {limit} m: evaluation reports places the network was trained on \
             (re-import with a test region: --test-region)"
        );
    }
    (line, s.metres < limit && !synthetic)
}

/// The separation `store` needs: [`SEPARATION_M`], or its own smaller negative radius.
fn separation_limit(store: &Store) -> f64 {
    store.manifest().mining.as_ref().map_or(SEPARATION_M, |m| m.r2_m.min(SEPARATION_M))
}

/// The train-to-test distance below which an evaluation is not of unseen places, metres (the
/// paper's negative radius).
pub const SEPARATION_M: f64 = 25.0;

fn subsample(mut ids: Vec<u64>, max: usize) -> Vec<u64> {
    if ids.len() > max {
        let step = ids.len() as f64 / max as f64;
        ids = (0..max).map(|k| ids[(k as f64 * step) as usize]).collect();
    }
    ids
}

/// The evaluation's images: every reference, and per column the queries (same-condition
/// queries of the test split as a control column, then the query split per condition).
pub struct QuerySet {
    /// Reference image ids.
    pub refs: Vec<u64>,
    /// (column name, query ids), same-condition control first.
    pub columns: Vec<(String, Vec<u64>)>,
}

/// A table with the positions it is computed from: (table, reference positions, query
/// positions, query columns).
pub type PreparedTable = (AccuracyTable, Vec<[f64; 2]>, Vec<[f64; 2]>, Vec<usize>);

impl QuerySet {
    /// The set of `store`, at most `max_queries` per column (evenly subsampled); None without
    /// references or queries.
    pub fn of(store: &Store, max_queries: usize) -> Option<Self> {
        let entries = store.entries();
        let refs: Vec<u64> = entries.iter().filter(|e| e.split == Split::Reference as u8).map(|e| e.image_id).collect();
        let ref_cond = entries[*refs.first()? as usize].condition;
        let ids = |split: Split, c: u8| -> Vec<u64> {
            entries.iter().filter(|e| e.split == split as u8 && e.condition == c).map(|e| e.image_id).collect()
        };
        let mut columns: Vec<(String, Vec<u64>)> = Vec::new();
        let same = ids(Split::Test, ref_cond);
        if !same.is_empty() {
            columns.push((format!("{SAME_PREFIX}{}", store.condition_name(ref_cond)), subsample(same, max_queries)));
        }
        for c in 0..store.manifest().conditions.len() as u8 {
            let q = ids(Split::Query, c);
            if !q.is_empty() {
                columns.push((store.condition_name(c).to_string(), subsample(q, max_queries)));
            }
        }
        (!columns.is_empty()).then_some(Self { refs, columns })
    }

    /// The validation set of `store`, at most `max_queries` per column: the query traversals'
    /// images outside the test region (split `val`) that lie within 5 m of a train-split
    /// image of the reference traversal, against those reference images. Never trained on,
    /// never the test region: settings and checkpoints are chosen on it, the test set reports.
    /// None without a reference traversal or such queries.
    /// A store whose layout has its own validation map (a sequence tagged `val-reference`, as
    /// `quarry store import vpr` tags `val/database`) is validated on it instead: that map
    /// against the other sequences' `val` images, per condition.
    pub fn validation(store: &Store, max_queries: usize) -> Option<Self> {
        let entries = store.entries();
        let tagged = store
            .manifest()
            .sequences
            .iter()
            .position(|s| s.conditions.iter().any(|c| c == quarry_store::manifest::VAL_REFERENCE));
        if let Some(map) = tagged.map(|s| s as u32) {
            let refs: Vec<u64> = entries.iter().filter(|e| e.sequence == map).map(|e| e.image_id).collect();
            let mut columns: Vec<(String, Vec<u64>)> = Vec::new();
            for c in 0..store.manifest().conditions.len() as u8 {
                let q: Vec<u64> = entries
                    .iter()
                    .filter(|e| e.sequence != map && e.split == Split::Val as u8 && e.condition == c)
                    .map(|e| e.image_id)
                    .collect();
                if !q.is_empty() {
                    columns.push((store.condition_name(c).to_string(), subsample(q, max_queries)));
                }
            }
            return (!refs.is_empty() && !columns.is_empty()).then_some(Self { refs, columns });
        }
        let first_ref = entries.iter().find(|e| e.split == Split::Reference as u8)?;
        let (ref_seq, ref_cond) = (first_ref.sequence, first_ref.condition);
        let refs: Vec<u64> = entries
            .iter()
            .filter(|e| e.sequence == ref_seq && e.split == Split::Train as u8)
            .map(|e| e.image_id)
            .collect();
        let ref_pos: Vec<[f64; 2]> = refs.iter().map(|&id| pos(store, id)).collect();
        let index = quarry_geo::GeoIndex::new(refs.clone(), ref_pos, vec![0.0; refs.len()]).ok()?;
        let query_seqs: std::collections::BTreeSet<u32> =
            entries.iter().filter(|e| e.split == Split::Query as u8).map(|e| e.sequence).collect();
        let mut columns: Vec<(String, Vec<u64>)> = Vec::new();
        for c in (0..store.manifest().conditions.len() as u8).filter(|&c| c != ref_cond) {
            let q: Vec<u64> = entries
                .iter()
                .filter(|e| e.split == Split::Val as u8 && e.condition == c && query_seqs.contains(&e.sequence))
                .filter(|e| !index.within([e.easting, e.northing], 5.0).is_empty())
                .map(|e| e.image_id)
                .collect();
            if !q.is_empty() {
                columns.push((store.condition_name(c).to_string(), subsample(q, max_queries)));
            }
        }
        (!columns.is_empty()).then_some(Self { refs, columns })
    }

    /// Keeps references at least `spacing` metres apart along each reference sequence (the
    /// paper's reference spacing L; 0 keeps all).
    pub fn with_spacing(mut self, store: &Store, spacing: f64) -> Self {
        if spacing > 0.0 {
            let mut last: Option<[f64; 2]> = None;
            self.refs.retain(|&id| {
                let p = pos(store, id);
                let keep = last.is_none_or(|l| ((p[0] - l[0]).powi(2) + (p[1] - l[1]).powi(2)).sqrt() >= spacing);
                if keep {
                    last = Some(p);
                }
                keep
            });
        }
        self
    }

    /// Query ids in column order.
    pub fn queries(&self) -> Vec<u64> {
        self.columns.iter().flat_map(|c| c.1.iter().copied()).collect()
    }

    /// The empty table (thresholds in metres) with the cross-condition mean and Recall@N at
    /// [`quarry_eval::RECALL_M`] (set `recall_m` on it for another radius), and the positions
    /// it is computed from.
    pub fn table(&self, store: &Store, thresholds: &[f64]) -> PreparedTable {
        let ref_pos: Vec<[f64; 2]> = self.refs.iter().map(|&id| pos(store, id)).collect();
        let mut qpos = Vec::new();
        let mut qcond = Vec::new();
        for (c, (_, ids)) in self.columns.iter().enumerate() {
            for &id in ids {
                qpos.push(pos(store, id));
                qcond.push(c);
            }
        }
        let set = EvalSet {
            refs: &ref_pos,
            queries: &qpos,
            query_condition: &qcond,
            conditions: self.columns.iter().map(|c| c.0.clone()).collect(),
            thresholds: thresholds.to_vec(),
            recall_m: quarry_eval::RECALL_M,
        };
        let mut table = set.table();
        // The mean is over the cross-condition columns, as in the paper; the same-condition
        // column is a control, and Nordland's low-texture frames are reported beside the mean.
        for (c, (name, _)) in self.columns.iter().enumerate() {
            table.in_mean[c] = !name.starts_with(SAME_PREFIX) && name != quarry_import::nordland::LOW_TEXTURE;
        }
        (table, ref_pos, qpos, qcond)
    }

    /// Adds the row `name` for descriptors of the references and of the queries (in
    /// [`QuerySet::queries`] order), `dim` wide, compared by inner product.
    pub fn add_row(
        &self,
        store: &Store,
        table: &mut AccuracyTable,
        name: &str,
        refs: &[f32],
        queries: &[f32],
        dim: usize,
    ) {
        let n = table.recall_n.iter().copied().max().unwrap_or(1);
        let ranked = quarry_eval::topk(refs, queries, dim, n);
        let row = self.with_eval_set(store, table, |set| set.retrieval_row(name, &ranked));
        table.rows.push(row);
    }

    /// Adds the ground-truth upper bound row.
    pub fn add_upper_bound(&self, store: &Store, table: &mut AccuracyTable) {
        let row = self.with_eval_set(store, table, |set| set.upper_bound_row());
        table.rows.push(row);
    }

    fn with_eval_set<R>(&self, store: &Store, table: &AccuracyTable, f: impl FnOnce(&EvalSet<'_>) -> R) -> R {
        let (_, ref_pos, qpos, qcond) = self.table(store, &table.thresholds);
        f(&EvalSet {
            refs: &ref_pos,
            queries: &qpos,
            query_condition: &qcond,
            conditions: table.conditions.clone(),
            thresholds: table.thresholds.clone(),
            recall_m: table.recall_m,
        })
    }
}

/// Raw-pixel descriptors of `ids` (a corrupt record gives a zero descriptor, so rows align).
pub fn raw_pixel_descriptors(store: &Store, ids: &[u64]) -> Vec<f32> {
    let d: Vec<Vec<f32>> = ids
        .par_iter()
        .map(|&id| store.decode_lenient(id).map(|img: RgbImage| raw_pixel_descriptor(&img)))
        .map(|d| d.unwrap_or_default())
        .collect();
    let dim = d.iter().map(|x| x.len()).max().unwrap_or(0);
    d.into_iter().flat_map(|x| if x.is_empty() { vec![0.0; dim] } else { x }).collect()
}

/// Top-1 retrieval with raw pixels: same-condition queries (test split, reference condition) and
/// cross-condition queries (query split, per condition) against the reference split.
pub fn raw_pixel_baseline(store: &Store) -> Result<Option<AccuracyTable>> {
    let Some(set) = QuerySet::of(store, BASELINE_MAX_QUERIES) else { return Ok(None) };
    let (mut table, ..) = set.table(store, &[5.0, 10.0, 15.0]);
    let refs = raw_pixel_descriptors(store, &set.refs);
    let dim = refs.len() / set.refs.len();
    if dim == 0 {
        bail!("no reference image of {} decodes", store.dir().display());
    }
    set.add_row(store, &mut table, "raw pixels", &refs, &raw_pixel_descriptors(store, &set.queries()), dim);
    set.add_upper_bound(store, &mut table);
    Ok(Some(table))
}

fn pos(store: &Store, id: u64) -> [f64; 2] {
    let e = &store.entries()[id as usize];
    [e.easting, e.northing]
}

/// Checks every record and lists the corrupt ones; fails when any is corrupt.
pub fn verify(args: &VerifyArgs) -> Result<()> {
    let store = crate::open_store(&args.store)?;
    let pb = crate::progress::bar(store.len() as u64, "verifying");
    let report = store.verify(args.decode, &|n| pb.set_position(n));
    pb.finish_and_clear();
    println!(
        "{}: checked {} records{}",
        args.store.display(),
        report.checked,
        if args.decode { " (decoded)" } else { "" }
    );
    if report.corrupt.is_empty() {
        println!("  all records intact");
        return Ok(());
    }
    for (id, why) in &report.corrupt {
        println!("  corrupt: {id}: {why}");
    }
    bail!(
        "{} of {} records are corrupt (ids above); readers skip them, or rebuild the store",
        report.corrupt.len(),
        report.checked
    )
}

/// Runs an importer.
pub fn import(cmd: ImportCommand) -> Result<()> {
    crate::import_cmd::run(cmd)
}

#[cfg(test)]
mod tests {
    use super::*;
    use quarry_store::BuildOptions;
    use quarry_world::{World, WorldConfig};

    #[test]
    fn reference_spacing_keeps_references_that_far_apart() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("s");
        let opts = BuildOptions { encode: Default::default(), metadata_only: true, source: "test".into() };
        World::generate(WorldConfig::new(3, 700)).write_store(&dir, opts, false, &|_, _| {}).unwrap();
        let store = crate::open_store(&dir).unwrap();
        let all = QuerySet::of(&store, 100).expect("the world has references and queries");
        let n = all.refs.len();
        assert_eq!(QuerySet::of(&store, 100).unwrap().with_spacing(&store, 0.0).refs.len(), n, "L = 0 keeps all");
        let spaced = QuerySet::of(&store, 100).unwrap().with_spacing(&store, 5.0);
        assert!(spaced.refs.len() < n && !spaced.refs.is_empty(), "{} of {n}", spaced.refs.len());
        for w in spaced.refs.windows(2) {
            let (a, b) = (pos(&store, w[0]), pos(&store, w[1]));
            assert!(((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt() >= 5.0);
        }
        assert!(all.columns.iter().all(|c| c.1.len() <= 100), "queries are capped per column");
    }

    #[test]
    fn the_validation_set_never_touches_the_test_region_or_trained_queries() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("s");
        let opts = BuildOptions { encode: Default::default(), metadata_only: true, source: "test".into() };
        World::generate(WorldConfig::new(3, 3000)).write_store(&dir, opts, false, &|_, _| {}).unwrap();
        let store = crate::open_store(&dir).unwrap();
        let test = QuerySet::of(&store, 10_000).unwrap();
        let val = QuerySet::validation(&store, 10_000).expect("the world has query traversals outside the test region");
        let e = store.entries();
        // The test region's easting: every test reference lies east of every validation image.
        let test_west = test.refs.iter().map(|&id| e[id as usize].easting).fold(f64::INFINITY, f64::min);
        let names: Vec<&str> = val.columns.iter().map(|c| c.0.as_str()).collect();
        assert_eq!(names, ["sun", "night", "rain", "snow", "roadworks"], "one column per query condition, no control");
        for (_, ids) in &val.columns {
            assert!(!ids.is_empty());
            for &id in ids {
                let q = &e[id as usize];
                assert_eq!(q.split, Split::Val as u8, "never a train or test image");
                assert!(q.easting < test_west, "outside the test region");
                let near = val.refs.iter().any(|&r| {
                    let p = pos(&store, r);
                    ((p[0] - q.easting).powi(2) + (p[1] - q.northing).powi(2)).sqrt() <= 5.0
                });
                assert!(near, "query {id} has a reference within 5 m");
            }
        }
        let ref_seq = e[test.refs[0] as usize].sequence;
        assert!(val
            .refs
            .iter()
            .all(|&r| e[r as usize].split == Split::Train as u8 && e[r as usize].sequence == ref_seq));
    }
}
