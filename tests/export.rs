//! `quarry export` and `quarry.models.load`: a network trained in quarry, rebuilt in PyTorch
//! from the export, gives the same descriptors as quarry's own network on the same images
//! (small CNN, VGG16 + NetVLAD, flattened VGG16).

#[path = "common/checkpoint.rs"]
mod checkpoint;
mod common;

use std::process::Command;

use quarry_trainer::{Arch, Network};

/// Pseudo-random u8 images (n, 180, 240, 3), seeded.
fn images(n: usize, seed: u64) -> Vec<u8> {
    let mut x = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    (0..n * 180 * 240 * 3)
        .map(|_| {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (x >> 56) as u8
        })
        .collect()
}

const PYTHON: &str = r#"
import sys, numpy as np, torch, quarry.models
model = quarry.models.load(sys.argv[1])
assert model.input_size == (240, 180), f"the size it trained at: {model.input_size}"
x = torch.from_numpy(np.fromfile(sys.argv[2], dtype=np.uint8).reshape(-1, 180, 240, 3).copy())
with torch.no_grad():
    d = model(x)
d.float().numpy().tofile(sys.argv[3])
"#;

#[test]
fn an_exported_network_gives_pytorch_the_descriptors_quarry_computes() {
    let tmp = tempfile::tempdir().unwrap();
    let px = images(2, 11);
    let px_path = tmp.path().join("images.u8");
    std::fs::write(&px_path, &px).unwrap();
    for (k, arch) in [Arch::Small, Arch::Vgg16Netvlad, Arch::Vgg16Flat].into_iter().enumerate() {
        let name = arch.name();
        let ckpt = checkpoint::random(&tmp.path().join(format!("ckpt-{name}")), arch, 20 + k as i64);
        // quarry's own descriptors, from the checkpoint's weights.
        let mut net = Network::new(arch, tch::Device::Cpu);
        net.vs.load(ckpt.join("weights.safetensors")).unwrap();
        let ours = tch::no_grad(|| net.forward(&tch::Tensor::from_slice(&px).view([2, 180, 240, 3])));
        let ours = Vec::<f32>::try_from(ours.flatten(0, 1)).unwrap();
        let out = tmp.path().join(format!("export-{name}"));
        let o = Command::new(env!("CARGO_BIN_EXE_quarry"))
            .arg("export")
            .arg(&ckpt)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert!(String::from_utf8_lossy(&o.stdout).contains("quarry.models.load"), "says how to load it");
        let config: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("config.json")).unwrap()).unwrap();
        assert_eq!(config["layout"]["arch"], name);
        assert_eq!(config["input_size"], serde_json::json!([240, 180]), "the size it trained at");
        let theirs_path = tmp.path().join(format!("desc-{name}.f32"));
        let py = Command::new(common::python())
            .args(["-c", PYTHON])
            .arg(&out)
            .arg(&px_path)
            .arg(&theirs_path)
            .output()
            .unwrap();
        assert!(py.status.success(), "{name}: {}", String::from_utf8_lossy(&py.stderr));
        let theirs: Vec<f32> = std::fs::read(&theirs_path)
            .unwrap()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        assert_eq!(theirs.len(), ours.len(), "{name}: descriptor size");
        assert_eq!(ours.len() as i64, 2 * net.dim());
        let worst = ours.iter().zip(&theirs).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        let scale = ours.iter().map(|a| a.abs()).fold(0f32, f32::max);
        assert!(
            worst <= 1e-4 * scale.max(1e-3) + 1e-6,
            "{name}: PyTorch differs from quarry by up to {worst} (largest value {scale})"
        );
    }
}
