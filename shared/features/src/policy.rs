//! Which training images the cache holds, and when rows are refreshed.
//!
//! Vocabulary: an *anchor* is one tuple's anchor image; a *training batch* (a step) is
//! `tuples_per_step` tuples (the paper's 2: 50 images); a *mining batch* is 512 anchors mined
//! together. The paper's window serves its `lookahead` anchors (250 = 125 training batches of
//! 2 tuples) and is re-embedded once for them.

/// A cache policy.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CachePolicy {
    /// The paper's: a sliding window of `window` train images plus the next `lookahead` anchors,
    /// re-embedded once for those anchors (defaults 1000 + 250: every 125 training batches of 2
    /// tuples).
    PaperWindow {
        /// Train images in the sliding window.
        window: usize,
        /// Upcoming anchors added to the window (the anchors it serves).
        lookahead: usize,
    },
    /// Every train image, each row updated whenever the trainer publishes its embedding.
    WholeDatabase,
}

impl CachePolicy {
    /// The paper's defaults.
    pub const PAPER: CachePolicy = CachePolicy::PaperWindow { window: 1000, lookahead: 250 };

    /// Rows cached during refresh `r`: for the paper's policy, window `r` of `train_order`
    /// (wrapping around) plus the anchors that refresh will mine (`anchors[r·L .. r·L + lookahead]`
    /// with L = lookahead); for the whole database, every row. Sorted, without duplicates.
    pub fn members(&self, r: usize, train_order: &[u32], anchors: &[u32]) -> Vec<u32> {
        let mut m: Vec<u32> = match *self {
            CachePolicy::WholeDatabase => {
                return train_order.iter().copied().collect::<std::collections::BTreeSet<_>>().into_iter().collect()
            }
            CachePolicy::PaperWindow { window, lookahead, .. } => {
                let n = train_order.len();
                let w = window.min(n);
                let mut v: Vec<u32> = (0..w).map(|i| train_order[(r * window + i) % n.max(1)]).collect();
                let start = (r * lookahead).min(anchors.len());
                v.extend_from_slice(&anchors[start..(start + lookahead).min(anchors.len())]);
                v
            }
        };
        m.sort_unstable();
        m.dedup();
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_window_slides_and_includes_upcoming_anchors() {
        let order: Vec<u32> = (0..3000).rev().collect();
        let anchors: Vec<u32> = (5000..6000).collect();
        let p = CachePolicy::PAPER;
        let m0 = p.members(0, &order, &anchors);
        assert_eq!(m0.len(), 1250);
        assert!(m0.contains(&2999) && m0.contains(&5000) && m0.contains(&5249) && !m0.contains(&5250));
        let m1 = p.members(1, &order, &anchors);
        assert!(m1.contains(&1999) && !m1.contains(&2999) && m1.contains(&5250));
        assert_eq!(CachePolicy::WholeDatabase.members(3, &order, &anchors).len(), 3000);
    }
}
