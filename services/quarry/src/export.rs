//! `quarry export`: a trained network that leaves quarry. Writes the checkpoint's weights as
//! safetensors in PyTorch naming (torchvision's `features.<i>`, `netvlad.*`) and a config
//! describing the network (`quarry.models.load` in the Python package rebuilds it from them).

use std::path::Path;

use anyhow::{Context, Result};

use crate::cli::ExportArgs;

/// Writes `bytes` to `path` through a temporary file, fsynced and renamed: a failed write
/// leaves what was there.
fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::File::open(&tmp).and_then(|f| f.sync_all()).with_context(|| format!("fsync {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {} into place", tmp.display()))
}

/// `quarry export`.
pub fn run(args: &ExportArgs) -> Result<()> {
    let ckpt = crate::eval_cmd::resolve_checkpoint(&args.checkpoint)?;
    let (net, step) = crate::eval_cmd::load_checkpoint(&ckpt, tch::Device::Cpu)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    // The checkpoint's weights are already safetensors in torchvision's naming: copied whole.
    let weights = ckpt.join("weights.safetensors");
    let bytes = std::fs::read(&weights).with_context(|| format!("reading {}", weights.display()))?;
    write_atomically(&args.out.join("model.safetensors"), &bytes)?;
    let config = serde_json::json!({
        "format": 1,
        "layout": net.layout(),
        "step": step,
        "checkpoint": ckpt.display().to_string(),
        "input": "uint8 images (N, H, W, 3), RGB, as the store decodes them",
        "output": "L2-normalised descriptors (N, descriptor_dim); quarry eval and quarry localize PCA-whiten them",
    });
    write_atomically(&args.out.join("config.json"), &serde_json::to_vec_pretty(&config)?)?;
    if let Ok(dir) = std::fs::File::open(&args.out) {
        let _ = dir.sync_all();
    }
    println!(
        "exported {} (step {step}, {}-d descriptors) to {}: model.safetensors, config.json\n\
         in PyTorch: model = quarry.models.load(\"{}\"); desc = model(images_uint8_nhwc)",
        net.arch.name(),
        net.dim(),
        args.out.display(),
        args.out.display()
    );
    Ok(())
}
