//! Embeddings onto the feature-update service: one implementation of the f16 wire rows for every
//! producer (the torch trainer, the refreshers, the null trainer and the Python client).

use quarry_proto::{FeatureUpdateHeader, MAX_UPDATE_ROWS};

use crate::{IpcError, SliceSender};

/// Publishes `rows` (row-major, `ids.len()` × `d`, f32) of `ids`, computed with the weights of
/// `step`, to the feature cache as f16, in messages of [`MAX_UPDATE_ROWS`] ids, followed by
/// `failed` (images that could not be embedded: the cache keeps their rows absent); `request`
/// and `window` name the refresh request and paper window answered (or `NO_REQUEST` /
/// `NO_WINDOW`). Returns the rows sent.
#[allow(clippy::too_many_arguments)]
pub fn publish_rows(
    tx: &SliceSender<FeatureUpdateHeader>,
    step: u64,
    ids: &[u64],
    d: usize,
    rows: &[f32],
    failed: &[u64],
    request: u64,
    window: u64,
) -> Result<u64, IpcError> {
    if rows.len() != ids.len() * d {
        return Err(IpcError {
            op: "publish features",
            service: "features".into(),
            detail: format!("{} values for {} rows of dimension {d}", rows.len(), ids.len()),
        });
    }
    // Rows first, then the failed ids, in one message where they fit (a refresh request's
    // answer is one message: the cache matches it whole).
    let all: Vec<u64> = ids.iter().chain(failed).copied().collect();
    for (c, chunk) in all.chunks(MAX_UPDATE_ROWS).enumerate() {
        let base = c * MAX_UPDATE_ROWS;
        let n_rows = ids.len().saturating_sub(base).min(chunk.len());
        tx.send_with(n_rows * d * 2, |h, bytes| {
            h.n_rows = n_rows as u32;
            h.n_failed = (chunk.len() - n_rows) as u32;
            h.dim = d as u32;
            h.step = step;
            h.request = request;
            h.window = window;
            h.ids[..chunk.len()].copy_from_slice(chunk);
            // Byte-wise: the payload has no alignment guarantee for f16.
            for (o, v) in bytes.chunks_exact_mut(2).zip(&rows[base * d..(base + n_rows) * d]) {
                o.copy_from_slice(&half::f16::from_f32(*v).to_le_bytes());
            }
        })?;
    }
    Ok(ids.len() as u64)
}
