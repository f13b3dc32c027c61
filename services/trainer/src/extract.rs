//! Descriptors of store images (for evaluation): decode on a helper thread, forward in
//! batches without gradients.

use tch::{Device, Kind, Tensor};

use crate::model::Network;
use quarry_store::{RgbImage, Store};

/// Descriptors (ids.len() × D, row-major f32) of images `ids`, resized to `size` (None: the
/// store's; a network is evaluated at the size it trained at), `batch` at a time; `progress` is
/// called with the number done.
pub fn extract(
    net: &Network,
    store: &Store,
    ids: &[u64],
    size: Option<(u32, u32)>,
    batch: usize,
    progress: &dyn Fn(usize),
) -> Result<Vec<f32>, String> {
    let mut out: Vec<f32> = Vec::new();
    let e = store.entry(*ids.first().ok_or("no images to extract")?).map_err(|e| e.to_string())?;
    let stored = (e.width as u32, e.height as u32);
    let (w, h) = size.unwrap_or(stored);
    let (tx, rx) = std::sync::mpsc::sync_channel::<Result<Vec<u8>, String>>(2);
    std::thread::scope(|s| {
        s.spawn(|| {
            let mut img = RgbImage::new(stored.0, stored.1);
            let n = (w * h * 3) as usize;
            for chunk in ids.chunks(batch) {
                let mut px = Vec::with_capacity(chunk.len() * n);
                for &id in chunk {
                    // A corrupt record (or one of another size) gives a black image rather than
                    // a hole in the table.
                    match store.decode_into(id, &mut img) {
                        Ok(()) if (img.width, img.height) == (w, h) => px.extend_from_slice(&img.pixels),
                        Ok(()) => px.extend_from_slice(&quarry_store::codec::resize(&img, w, h).pixels),
                        Err(_) => px.resize(px.len() + n, 0),
                    }
                }
                if tx.send(Ok(px)).is_err() {
                    return;
                }
            }
        });
        let mut done = 0;
        for chunk in ids.chunks(batch) {
            let px = rx.recv().map_err(|_| "decoder thread stopped".to_string())??;
            let t = Tensor::from_slice(&px).view([chunk.len() as i64, h as i64, w as i64, 3]);
            let d = tch::no_grad(|| net.forward(&t)).to_device(Device::Cpu).to_kind(Kind::Float);
            out.extend(Vec::<f32>::try_from(d.flatten(0, 1)).map_err(|e| e.to_string())?);
            done += chunk.len();
            progress(done);
        }
        Ok::<_, String>(())
    })?;
    Ok(out)
}
