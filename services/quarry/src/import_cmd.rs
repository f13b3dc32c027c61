//! `quarry store import ...`: dataset importers behind the CLI.

use std::path::Path;

use anyhow::{Context, Result};

use quarry_import::regions::{self, RegionOptions, TestRegion};
use quarry_import::{
    cold, csv_import, nordland, pipeline, pittsburgh, robotcar, vpr, ImportItem, ImportOptions, ImportReport,
};
use quarry_store::{ManifestParts, RgbImage, Split};

use crate::cli::{ImportCommand, ImportCommon};

/// Runs the chosen importer and prints its report.
pub fn run(cmd: ImportCommand) -> Result<()> {
    type Loader = fn(&Path) -> Result<RgbImage, String>;
    // The splits the layout itself gives (a CSV's split column: None; vpr's folders: Given),
    // else drawn by place; and where query traversals outside the test region go.
    let (mut items, parts, report, common, loader, source, given, queries_outside): (
        Vec<ImportItem>,
        ManifestParts,
        ImportReport,
        ImportCommon,
        Loader,
        String,
        Option<TestRegion>,
        Split,
    ) = match cmd {
        ImportCommand::Csv { csv, images, split, reference, queries, common } => {
            let fallback = match split.as_deref() {
                Some(s) => Some(
                    csv_import::parse_split(s)
                        .with_context(|| format!("unknown --split {s:?} (train, val, test, query, reference)"))?,
                ),
                None => None,
            };
            let (mut i, p, r) = csv_import::read(&csv, &images, fallback)?;
            let by_place = fallback.is_none() && !csv_import::has_split_column(&csv)?;
            if by_place {
                csv_import::traversal_roles(&mut i, &p, reference.as_deref(), &queries, &csv)?;
            } else if reference.is_some() || !queries.is_empty() {
                anyhow::bail!(
                    "--reference and --queries draw splits by place; the CSV's split column or --split gives them \
                     here: drop one or the other"
                );
            }
            let source = format!("quarry store import csv {}", csv.display());
            let given = (!by_place).then_some(TestRegion::None);
            (i, p, r, common, pipeline::load_rgb, source, given, Split::Train)
        }
        ImportCommand::Robotcar { root, sequences, reference, queries, every, common } => {
            anyhow::ensure!(every >= 1, "--every must be at least 1");
            let opts = robotcar::RobotcarOptions { root: root.clone(), sequences, reference, queries, every };
            let (i, p, r) = robotcar::read(&opts)?;
            let source = format!("quarry store import robotcar {}", root.display());
            (i, p, r, common, robotcar::load, source, None, Split::Val)
        }
        ImportCommand::Pittsburgh { mat, images, queries_root, keep_pitch2, max_ref_dist, common } => {
            let opts =
                pittsburgh::PittsburghOptions { mat: mat.clone(), images, queries_root, keep_pitch2, max_ref_dist };
            let (i, p, r) = pittsburgh::read(&opts)?;
            let source = format!("quarry store import pittsburgh {}", mat.display());
            (i, p, r, common, pipeline::load_rgb, source, None, Split::Train)
        }
        ImportCommand::Vpr { root, common } => {
            let (i, p, r) = vpr::read(&root)?;
            let source = format!("quarry store import vpr {}", root.display());
            (i, p, r, common, pipeline::load_rgb, source, Some(TestRegion::Given), Split::Val)
        }
        ImportCommand::Nordland { root, spacing_m, buffer_frames, common } => {
            let (i, p, r) =
                nordland::read(&nordland::NordlandOptions { root: root.clone(), spacing_m, buffer_frames })?;
            let source = format!("quarry store import nordland {} --spacing-m {spacing_m}", root.display());
            (i, p, r, common, pipeline::load_rgb, source, Some(TestRegion::Given), Split::Val)
        }
        ImportCommand::Cold { root, reference, queries, common } => {
            let opts = cold::ColdOptions { root: root.clone(), reference, queries };
            let (i, p, r) = cold::read(&opts)?;
            let source = format!("quarry store import cold {}", root.display());
            (i, p, r, common, pipeline::load_rgb, source, None, Split::Val)
        }
    };
    let asked = common.test_region.as_deref().map(str::parse::<TestRegion>).transpose().map_err(anyhow::Error::msg)?;
    let region = match (&given, asked) {
        (Some(TestRegion::None), Some(r)) if r != TestRegion::None => anyhow::bail!(
            "--test-region {r}: the CSV's split column (or --split) gives the splits; drop one or the other"
        ),
        (Some(TestRegion::Given), Some(r)) if r != TestRegion::None => anyhow::bail!(
            "--test-region {r}: this layout's folders give the splits; only `none` (no buffer either) applies"
        ),
        (_, Some(r)) => r,
        (Some(g), None) => g.clone(),
        (None, None) => regions::DEFAULT_TEST_REGION,
    };
    let queries_outside = match common.queries_outside.as_deref() {
        None => queries_outside,
        Some("val") => Split::Val,
        Some("train") => Split::Train,
        Some(other) => anyhow::bail!("--queries-outside {other:?}: use val or train"),
    };
    let buffer_m =
        common.buffer_m.unwrap_or_else(|| parts.mining.as_ref().map_or(regions::DEFAULT_BUFFER_M, |m| m.r2_m));
    let regions = regions::separate(&mut items, &RegionOptions { region: region.clone(), buffer_m, queries_outside })
        .map_err(anyhow::Error::msg)?;
    println!("{regions}");
    if region == TestRegion::None {
        let why = if given.is_some() { "the CSV's split column or --split" } else { "--test-region none" };
        println!(
            "note: no test region ({why}): the splits are as given, not drawn by place{}",
            match regions.separation_m {
                Some(d) if d < buffer_m => format!(
                    "; a train image lies {d:.1} m from an evaluated one (under {buffer_m} m): `quarry eval` on this \
                     store reports places trained on"
                ),
                _ => String::new(),
            }
        );
    }
    anyhow::ensure!((16..=4096).contains(&common.longer_side), "--longer-side must be within 16..=4096");
    let opts = ImportOptions {
        out: common.out.clone(),
        encode: crate::encode_options(&common.encode),
        longer_side: common.longer_side,
        resume: common.encode.resume,
        source,
    };
    println!(
        "found {} images to import ({} records skipped while reading metadata)",
        items.len(),
        report.skipped_total()
    );
    let pb = crate::progress::bar(items.len() as u64, "importing");
    let report = pipeline::write_store(&items, parts, &opts, report, &loader, &|done, _| pb.set_position(done))
        .with_context(|| format!("importing into {}", common.out.display()))?;
    pb.finish_and_clear();
    println!("imported into {}: {report}", common.out.display());
    Ok(())
}
