//! Writing a world into a store: render and encode in parallel, append in id order, checkpoint
//! after every chunk so an interrupted build resumes where it stopped.

use std::path::Path;

use rayon::prelude::*;

use quarry_store::{
    codec, BuildOptions, Frame, ImageMeta, Manifest, ManifestParts, RgbImage, SequenceInfo, StoreBuilder,
};

use crate::{Pose, World};

/// Images rendered between two checkpoints.
const CHUNK: usize = 512;

/// Why writing a synthetic store failed.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    /// The store build failed.
    #[error(transparent)]
    Build(#[from] quarry_store::StoreBuildError),
    /// Encoding an image failed.
    #[error("encoding synthetic image {id}: {source}")]
    Encode {
        /// Image id.
        id: u64,
        /// Codec error.
        source: quarry_store::CodecError,
    },
}

impl World {
    /// Renders the image of a pose.
    pub fn render(&self, pose: &Pose) -> RgbImage {
        let cam = &self.config.camera;
        let mut img = RgbImage::new(cam.width, cam.height);
        crate::render::render(&self.town, &self.traversals[pose.traversal as usize], pose, cam, &mut img);
        img
    }

    /// Renders the image of a pose with `parts` of its look taken from condition `from`
    /// ([`crate::render::render_swapped`]): a counterfactual view of the same place and moment.
    pub fn render_swapped(&self, pose: &Pose, from: crate::Condition, parts: &[crate::render::LookPart]) -> RgbImage {
        let cam = &self.config.camera;
        let mut img = RgbImage::new(cam.width, cam.height);
        let tr = &self.traversals[pose.traversal as usize];
        crate::render::render_swapped(&self.town, tr, pose, cam, from, parts, &mut img);
        img
    }

    /// The manifest parts describing this world's sequences and conditions.
    pub fn manifest_parts(&self) -> ManifestParts {
        ManifestParts {
            frame: Frame { kind: "local".into(), zone: String::new() },
            conditions: World::condition_names(),
            sequences: self
                .traversals
                .iter()
                .map(|t| SequenceInfo {
                    name: format!("synth-{:03}-{}", t.id, t.condition.name()),
                    conditions: vec![t.condition.name().to_string(), t.role.tag().to_string()],
                    date: String::new(),
                })
                .collect(),
            mining: None,
        }
    }

    /// Writes the world into a store at `target` (pixels unless `opts.metadata_only`).
    /// `progress(done, total)` is called after every chunk. Returns the manifest and how many
    /// images an interrupted build had already written (0 for a fresh build).
    pub fn write_store(
        &self,
        target: &Path,
        opts: BuildOptions,
        resume: bool,
        progress: &(dyn Fn(u64, u64) + Sync),
    ) -> Result<(Manifest, u64), SynthError> {
        let mut b = if resume { StoreBuilder::resume(target, opts)? } else { StoreBuilder::create(target, opts)? };
        let total = self.poses.len() as u64;
        let start = b.len() as usize;
        let cam = &self.config.camera;
        let metadata_only = b.options().metadata_only;
        let enc = b.options().encode;
        progress(start as u64, total);
        for chunk in self.poses[start.min(self.poses.len())..].chunks(CHUNK) {
            let payloads: Vec<Option<Vec<u8>>> = if metadata_only {
                vec![None; chunk.len()]
            } else {
                chunk
                    .par_iter()
                    .map(|p| {
                        codec::encode(&self.render(p), &enc)
                            .map(Some)
                            .map_err(|source| SynthError::Encode { id: p.image_id, source })
                    })
                    .collect::<Result<_, _>>()?
            };
            for (p, payload) in chunk.iter().zip(payloads) {
                let meta = ImageMeta {
                    easting: p.x,
                    northing: p.y,
                    yaw: p.yaw,
                    timestamp_us: p.t_us,
                    sequence: p.traversal,
                    condition: self.traversals[p.traversal as usize].condition as u8,
                    split: p.split,
                    width: cam.width as u16,
                    height: cam.height as u16,
                };
                b.push(&meta, payload.as_deref())?;
            }
            b.checkpoint()?;
            progress(b.len(), total);
        }
        Ok((b.finish(self.manifest_parts())?, start as u64))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::WorldConfig;
    use quarry_store::{Codec, EncodeOptions, Store};

    fn opts(codec: Codec) -> BuildOptions {
        BuildOptions { encode: EncodeOptions { codec, ..Default::default() }, metadata_only: false, source: "t".into() }
    }

    #[test]
    fn same_seed_same_bytes() {
        let tmp = tempfile::tempdir().unwrap();
        let w = World::generate(WorldConfig::new(5, 300));
        let w2 = World::generate(WorldConfig::new(5, 300));
        w.write_store(&tmp.path().join("a"), opts(Codec::Png), false, &|_, _| {}).unwrap();
        w2.write_store(&tmp.path().join("b"), opts(Codec::Png), false, &|_, _| {}).unwrap();
        for f in ["images.bin", "index.bin", "manifest.toml"] {
            let a = std::fs::read(tmp.path().join("a").join(f)).unwrap();
            let b = std::fs::read(tmp.path().join("b").join(f)).unwrap();
            assert!(a == b, "{f} differs between two builds with the same seed");
        }
    }

    #[test]
    fn resume_gives_the_same_store_as_one_build() {
        let tmp = tempfile::tempdir().unwrap();
        let w = World::generate(WorldConfig::new(6, 1500));
        w.write_store(&tmp.path().join("full"), opts(Codec::Jpeg), false, &|_, _| {}).unwrap();
        // Interrupt a build after its first chunk by failing from the progress callback's thread.
        let target = tmp.path().join("resumed");
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            w.write_store(&target, opts(Codec::Jpeg), false, &|done, _| assert!(done < 1000, "simulated kill"))
        }));
        assert!(r.is_err());
        assert!(!target.exists(), "nothing committed by the interrupted build");
        w.write_store(&target, opts(Codec::Jpeg), true, &|_, _| {}).unwrap();
        for f in ["images.bin", "index.bin"] {
            let a = std::fs::read(tmp.path().join("full").join(f)).unwrap();
            let b = std::fs::read(target.join(f)).unwrap();
            assert!(a == b, "{f} differs after resume");
        }
        // SAFETY: private test directory, not modified while open.
        let s = unsafe { Store::open(&target) }.unwrap();
        assert_eq!(s.len(), w.poses.len());
    }

    #[test]
    fn rendered_images_vary_by_place_and_condition() {
        let w = World::generate(WorldConfig::new(2, 2000));
        let mean = |img: &RgbImage| img.pixels.iter().map(|&v| v as f64).sum::<f64>() / img.pixels.len() as f64;
        let by_cond = |c: crate::Condition| {
            let p = w.poses.iter().find(|p| w.traversals[p.traversal as usize].condition == c).unwrap();
            mean(&w.render(p))
        };
        let (day, night, snow) =
            (by_cond(crate::Condition::Overcast), by_cond(crate::Condition::Night), by_cond(crate::Condition::Snow));
        assert!(night < day * 0.5, "night {night} vs day {day}");
        assert!(snow > day, "snow {snow} vs day {day}");
        let a = w.render(&w.poses[10]);
        let b = w.render(&w.poses[60]);
        assert_ne!(a, b);
    }
}
