//! `quarry export`: a trained network that leaves quarry. Writes the checkpoint's weights as
//! safetensors in PyTorch naming (torchvision's `features.<i>`, `netvlad.*`) and a config
//! describing the network (`quarry.models.load` in the Python package rebuilds it from them).

use anyhow::{Context, Result};
use quarry_store::writer::write_atomic;

use crate::cli::ExportArgs;

/// `quarry export`.
pub fn run(args: &ExportArgs) -> Result<()> {
    let ckpt = crate::eval_cmd::resolve_checkpoint(&args.checkpoint)?;
    let crate::eval_cmd::Loaded { net, step, size } = crate::eval_cmd::load_checkpoint(&ckpt, tch::Device::Cpu)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    // The checkpoint's weights are already safetensors in torchvision's naming: copied whole.
    let weights = ckpt.join("weights.safetensors");
    let bytes = std::fs::read(&weights).with_context(|| format!("reading {}", weights.display()))?;
    // Each file written whole or not at all (a failed write leaves what was there).
    write_atomic(&args.out.join("model.safetensors"), &bytes)?;
    let config = serde_json::json!({
        "format": 1,
        "layout": net.layout(),
        "step": step,
        "checkpoint": ckpt.display().to_string(),
        "input": "uint8 images (N, H, W, 3), RGB, as the store decodes them, resized to input_size",
        // [width, height] the network trained at (null: not recorded; the store's size).
        "input_size": size.map(|(w, h)| [w, h]),
        "output": "L2-normalised descriptors (N, descriptor_dim); quarry eval and quarry localize PCA-whiten them",
    });
    write_atomic(&args.out.join("config.json"), &serde_json::to_vec_pretty(&config)?)?;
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
