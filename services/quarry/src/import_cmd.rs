//! `quarry store import ...`: dataset importers behind the CLI.

use std::path::Path;

use anyhow::{Context, Result};

use quarry_import::{cold, csv_import, pipeline, pittsburgh, robotcar, ImportItem, ImportOptions, ImportReport};
use quarry_store::{ManifestParts, RgbImage};

use crate::cli::{ImportCommand, ImportCommon};

/// Runs the chosen importer and prints its report.
pub fn run(cmd: ImportCommand) -> Result<()> {
    type Loader = fn(&Path) -> Result<RgbImage, String>;
    let (items, parts, report, common, loader, source): (
        Vec<ImportItem>,
        ManifestParts,
        ImportReport,
        ImportCommon,
        Loader,
        String,
    ) = match cmd {
        ImportCommand::Csv { csv, images, split, common } => {
            let split = csv_import::parse_split(&split)
                .with_context(|| format!("unknown --split {split:?} (train, val, test, query, reference)"))?;
            let (i, p, r) = csv_import::read(&csv, &images, split)?;
            (i, p, r, common, pipeline::load_rgb, format!("quarry store import csv {}", csv.display()))
        }
        ImportCommand::Robotcar { root, sequences, reference, queries, every, common } => {
            anyhow::ensure!(every >= 1, "--every must be at least 1");
            let opts = robotcar::RobotcarOptions { root: root.clone(), sequences, reference, queries, every };
            let (i, p, r) = robotcar::read(&opts)?;
            (i, p, r, common, robotcar::load, format!("quarry store import robotcar {}", root.display()))
        }
        ImportCommand::Pittsburgh { mat, images, queries_root, keep_pitch2, max_ref_dist, common } => {
            let opts =
                pittsburgh::PittsburghOptions { mat: mat.clone(), images, queries_root, keep_pitch2, max_ref_dist };
            let (i, p, r) = pittsburgh::read(&opts)?;
            (i, p, r, common, pipeline::load_rgb, format!("quarry store import pittsburgh {}", mat.display()))
        }
        ImportCommand::Cold { root, reference, queries, common } => {
            let opts = cold::ColdOptions { root: root.clone(), reference, queries };
            let (i, p, r) = cold::read(&opts)?;
            (i, p, r, common, pipeline::load_rgb, format!("quarry store import cold {}", root.display()))
        }
    };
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
