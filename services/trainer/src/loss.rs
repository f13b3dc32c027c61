//! Every loss of the paper, on L2-normalised descriptors with squared Euclidean distances.
//! Inputs per batch of T tuples: anchors `a` (T, D), positives `p` (T, P, D), negatives `n`
//! (T, N, D), the quadruplet's other negative `o` (T, D), and the anchor–positive metric
//! distances `dist_m` (T, P). Each loss is the mean over the tuples of the batch.

use tch::{Kind, Reduction, Tensor};

/// Which loss.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LossKind {
    /// Closest positive; sum of hinges over negatives.
    Triplet,
    /// Triplet plus the second margin against the other negative.
    Quadruplet,
    /// Triplet with the max over negatives.
    LazyTriplet,
    /// Quadruplet with the max in both terms.
    LazyQuadruplet,
    /// Hausdorff ("evil") triplet: the farthest positive.
    EvilTriplet,
    /// Hausdorff quadruplet.
    EvilQuadruplet,
    /// Triplet plus λ × the squared feature-vs-metric distance term.
    TripletDistance,
    /// Triplet plus λ × a Huber loss on the same term.
    TripletHuber,
    /// Product of the top-r singular values of P − a minus that of N − a, plus the margin.
    Volume,
    /// The volume loss plus `triplet_weight` × the triplet loss: the volume terms shape the
    /// spread of positives and negatives, the hinges keep every negative beyond the closest
    /// positive (the volume loss alone lets one negative sit nearer than every positive).
    VolumeTriplet,
    /// The volume loss plus `triplet_weight` × hinges on log distances, Σ max(0, m1 + log d⁺ −
    /// log dₙ): each negative must sit a factor e^m1 beyond the closest positive. Scale-free like
    /// the log volume loss, which lets the features shrink below volume-triplet's fixed margin;
    /// tried on a validation world and not kept (docs/experiments.md, "Where the rain collapse comes from").
    VolumeRatio,
    /// Multi-similarity (Wang et al. 2019, as current VPR training uses it, e.g. GSV-Cities and
    /// MixVPR) with its own pair mining inside each tuple: a comparison row beside the paper's
    /// losses, not one of them. Constants [`MS_ALPHA`], [`MS_BETA`], [`MS_BASE`], [`MS_EPS`].
    MultiSimilarity,
}

/// Multi-similarity's weight of the positive pairs (GSV-Cities' 1).
pub const MS_ALPHA: f64 = 1.0;
/// Multi-similarity's weight of the negative pairs (GSV-Cities' 50).
pub const MS_BETA: f64 = 50.0;
/// Multi-similarity's similarity offset λ (GSV-Cities' 0).
pub const MS_BASE: f64 = 0.0;
/// Multi-similarity's pair-mining margin ε (GSV-Cities' 0.1).
pub const MS_EPS: f64 = 0.1;

impl LossKind {
    /// Every loss, in the order tables show them.
    pub const ALL: [LossKind; 12] = [
        Self::Triplet,
        Self::Quadruplet,
        Self::LazyTriplet,
        Self::LazyQuadruplet,
        Self::EvilTriplet,
        Self::EvilQuadruplet,
        Self::TripletDistance,
        Self::TripletHuber,
        Self::Volume,
        Self::VolumeTriplet,
        Self::VolumeRatio,
        Self::MultiSimilarity,
    ];

    /// The spec/CLI name (kebab-case).
    pub fn name(self) -> &'static str {
        match self {
            Self::Triplet => "triplet",
            Self::Quadruplet => "quadruplet",
            Self::LazyTriplet => "lazy-triplet",
            Self::LazyQuadruplet => "lazy-quadruplet",
            Self::EvilTriplet => "evil-triplet",
            Self::EvilQuadruplet => "evil-quadruplet",
            Self::TripletDistance => "triplet-distance",
            Self::TripletHuber => "triplet-huber",
            Self::Volume => "volume",
            Self::VolumeTriplet => "volume-triplet",
            Self::VolumeRatio => "volume-ratio",
            Self::MultiSimilarity => "multi-similarity",
        }
    }

    /// Parses a name.
    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == s)
    }

    /// Whether the tuples need the other negative.
    pub fn needs_other(self) -> bool {
        matches!(self, Self::Quadruplet | Self::LazyQuadruplet | Self::EvilQuadruplet)
    }
}

/// How the volume loss is formed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VolumeForm {
    /// As released: Π σ⁺ − Π σ⁻ + margin (unbounded below).
    Plain,
    /// In the log domain: Σ log σ⁺ − Σ log σ⁻ + margin (scale-free; σ clamped at 1e-12).
    Log,
    /// Hinged: max(0, Π σ⁺ − Π σ⁻ + margin).
    Hinged,
}

/// Loss constants (the paper's defaults).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LossConfig {
    /// First margin (triplet terms).
    pub m1: f64,
    /// Second margin (quadruplet's other-negative terms).
    pub m2: f64,
    /// Weight of the distance term.
    pub lambda: f64,
    /// Largest squared feature distance (2 for unit vectors): feature term = ‖f_p − f_a‖² / this.
    pub f_max2: f64,
    /// Metric distance that maps to f_max², metres.
    pub d_max_m: f64,
    /// Huber threshold of the Huber distance term.
    pub huber_delta: f64,
    /// Singular values in the volume products.
    pub rank: i64,
    /// Margin of the volume loss.
    pub volume_margin: f64,
    /// Form of the volume loss.
    pub volume_form: VolumeForm,
    /// Weight of the triplet term of `volume-triplet` and `volume-ratio`.
    pub triplet_weight: f64,
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            m1: 0.1,
            m2: 0.2,
            lambda: 0.5,
            f_max2: 2.0,
            d_max_m: 10.0,
            huber_delta: 0.1,
            rank: 10,
            volume_margin: 0.1,
            volume_form: VolumeForm::Plain,
            triplet_weight: 1.0,
        }
    }
}

/// The embedded tuples of one batch.
pub struct Tuples<'a> {
    /// Anchors (T, D).
    pub a: &'a Tensor,
    /// Positives (T, P, D).
    pub p: &'a Tensor,
    /// Negatives (T, N, D).
    pub n: &'a Tensor,
    /// Other negatives (T, D), for the quadruplet losses.
    pub o: Option<&'a Tensor>,
    /// Anchor–positive metric distances (T, P), metres.
    pub dist_m: &'a Tensor,
    /// Distinct positives per tuple (T, int64), where the miner had to repeat some (a place
    /// with one true match, as Nordland's frames): the volume loss then uses that many singular
    /// values on both sides. None: every positive distinct.
    pub distinct_p: Option<&'a Tensor>,
}

/// Squared distances of each row of `x` (T, K, D) to `y` (T, D): (T, K).
fn sqdist(x: &Tensor, y: &Tensor) -> Tensor {
    (x - y.unsqueeze(1)).square().sum_dim_intlist(2i64, false, None::<Kind>)
}

/// Sum or max over the last dimension. The max is ATen's `max(dim)`: with ties the gradient
/// goes to one element, as in the released code and in python torch.
fn reduce(h: &Tensor, lazy: bool) -> Tensor {
    if lazy {
        h.max_dim(1, false).0
    } else {
        h.sum_dim_intlist(1i64, false, None::<Kind>)
    }
}

/// Product (or, in the log form, sum of logs) of the top-`rank` singular values of each (K, D)
/// matrix in `s` (T, K, D), or of the top `ranks[t]` (T, int64) where given. Only the singular
/// values are differentiated, whose gradient U diag(g) Vᵀ stays finite for repeated or zero
/// values (rank-deficient tuples).
fn top_singular(s: &Tensor, rank: i64, ranks: Option<&Tensor>, log: bool) -> Tensor {
    let (_, sv, _) = s.svd(true, true);
    let r = rank.min(sv.size()[1]);
    let top = sv.narrow(-1, 0, r);
    // Values past a tuple's own rank count as 1: a factor of 1, a log of 0.
    let top = match ranks {
        Some(k) => {
            let keep = Tensor::arange(r, (Kind::Int64, top.device()))
                .unsqueeze(0)
                .lt_tensor(&k.to_device(top.device()).unsqueeze(1));
            top.where_self(&keep, &top.ones_like())
        }
        None => top,
    };
    if log {
        top.clamp_min(1e-12).log().sum_dim_intlist(-1i64, false, None::<Kind>)
    } else {
        top.prod_dim_int(-1, false, None::<Kind>)
    }
}

/// The volume loss of each tuple (T), in the form `c.volume_form`. A tuple with fewer distinct
/// positives than `c.rank` ([`Tuples::distinct_p`]) uses that many singular values for both
/// P − a and N − a: copies of one positive span one direction, and the product of the rest
/// (zeros, their logs unbounded below) would reward nothing the network can change.
fn volume(t: &Tuples<'_>, c: &LossConfig) -> Tensor {
    let log = c.volume_form == VolumeForm::Log;
    let ranks = t.distinct_p.map(|d| d.clamp(1, c.rank));
    let plus = top_singular(&(t.p - t.a.unsqueeze(1)), c.rank, ranks.as_ref(), log);
    let minus = top_singular(&(t.n - t.a.unsqueeze(1)), c.rank, ranks.as_ref(), log);
    let v = plus - minus + c.volume_margin;
    if c.volume_form == VolumeForm::Hinged {
        v.clamp_min(0.0)
    } else {
        v
    }
}

/// Multi-similarity per tuple (T): with s = 1 − d²/2 the cosine similarity of the anchor to each
/// positive and negative, a negative counts when s + ε exceeds the least similar positive's, a
/// positive when s − ε falls below the most similar negative's, and the loss is
/// log(1 + Σ e^(−α(s⁺ − λ))) / α + log(1 + Σ e^(β(s⁻ − λ))) / β over the pairs that count.
fn multi_similarity(dp: &Tensor, dn: &Tensor) -> Tensor {
    let (sp, sn): (Tensor, Tensor) = (-(dp / 2.0) + 1.0, -(dn / 2.0) + 1.0);
    let keep_n = (&sn + MS_EPS).gt_tensor(&sp.min_dim(1, true).0);
    let keep_p = (&sp - MS_EPS).lt_tensor(&sn.max_dim(1, true).0);
    // log(1 + Σ over kept e^x): pairs left out are -inf beside a 0 for the 1.
    let soft = |x: Tensor, keep: &Tensor| {
        let x = x.where_self(keep, &x.full_like(f64::NEG_INFINITY));
        Tensor::cat(&[x.zeros_like().narrow(1, 0, 1), x], 1).logsumexp(1i64, false)
    };
    soft((sp - MS_BASE) * -MS_ALPHA, &keep_p) / MS_ALPHA + soft((sn - MS_BASE) * MS_BETA, &keep_n) / MS_BETA
}

/// The loss `kind` of a batch (a scalar tensor with gradient): the mean of [`per_tuple`].
pub fn loss(kind: LossKind, t: &Tuples<'_>, c: &LossConfig) -> Tensor {
    per_tuple(kind, t, c).mean(None::<Kind>)
}

/// The loss `kind` of each tuple (T, with gradient); the distance terms are averaged over each
/// tuple's positives, so the mean over tuples is the batch loss.
pub fn per_tuple(kind: LossKind, t: &Tuples<'_>, c: &LossConfig) -> Tensor {
    use LossKind::*;
    let need_other = || t.o.expect("quadruplet losses need the other negative (mine with quadruplet = true)");
    if kind == Volume {
        return volume(t, c);
    }
    if kind == VolumeTriplet {
        return volume(t, c) + per_tuple(Triplet, t, c) * c.triplet_weight;
    }
    let dp = sqdist(t.p, t.a); // (T, P)
    let dn = sqdist(t.n, t.a); // (T, N)
    if kind == MultiSimilarity {
        return multi_similarity(&dp, &dn);
    }
    if kind == VolumeRatio {
        let log = |x: Tensor| x.clamp_min(1e-12).log();
        let d_plus = log(dp.min_dim(1, true).0);
        let h = (d_plus + c.m1 - log(dn)).clamp_min(0.0).sum_dim_intlist(1i64, false, None::<Kind>);
        return volume(t, c) + h * c.triplet_weight;
    }
    let d_plus = match kind {
        EvilTriplet | EvilQuadruplet => dp.max_dim(1, true).0,
        _ => dp.min_dim(1, true).0,
    };
    let lazy = matches!(kind, LazyTriplet | LazyQuadruplet);
    let mut l = reduce(&(d_plus.shallow_clone() + c.m1 - &dn).clamp_min(0.0), lazy);
    if kind.needs_other() {
        let dno = sqdist(t.n, need_other()); // (T, N): each negative to the other negative
        l += reduce(&(d_plus + c.m2 - dno).clamp_min(0.0), lazy);
    }
    if matches!(kind, TripletDistance | TripletHuber) {
        let f = &dp / c.f_max2;
        let m = t.dist_m.square() / (c.d_max_m * c.d_max_m);
        let term = match kind {
            TripletDistance => (f - m).square(),
            _ => f.huber_loss(&m, Reduction::None, c.huber_delta),
        };
        l += term.mean_dim(1i64, false, None::<Kind>) * c.lambda;
    }
    l
}

/// Squared feature distances of each tuple's positives and negatives to its anchor, (T, P) and
/// (T, N): what the losses compare, for the per-condition diagnostics.
pub fn distances(t: &Tuples<'_>) -> (Tensor, Tensor) {
    (sqdist(t.p, t.a), sqdist(t.n, t.a))
}

/// Splits a batch's descriptors (T × per_tuple, D) into the tensors of [`Tuples`]; the layout is
/// the decoder's: per tuple the anchor, `n_pos` positives, `n_neg` negatives, then the other
/// negative when `other`.
pub fn split_tuples(
    desc: &Tensor,
    tuples: i64,
    n_pos: i64,
    n_neg: i64,
    other: bool,
) -> (Tensor, Tensor, Tensor, Option<Tensor>) {
    let per = 1 + n_pos + n_neg + other as i64;
    let d = desc.size()[1];
    let x = desc.view([tuples, per, d]);
    let a = x.select(1, 0);
    let p = x.narrow(1, 1, n_pos);
    let n = x.narrow(1, 1 + n_pos, n_neg);
    let o = other.then(|| x.select(1, 1 + n_pos + n_neg));
    (a, p, n, o)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    /// One tuple: anchor e0, positives and negatives at the given cosine similarities to it.
    fn tuple(sp: &[f64], sn: &[f64]) -> (Tensor, Tensor, Tensor) {
        let at = |s: f64| [s, (1.0 - s * s).sqrt()];
        let rows = |v: &[f64]| {
            let x: Vec<f64> = v.iter().flat_map(|&s| at(s)).collect();
            Tensor::from_slice(&x).view([1, v.len() as i64, 2])
        };
        (Tensor::from_slice(&[1.0f64, 0.0]).view([1, 2]), rows(sp), rows(sn))
    }

    #[test]
    fn multi_similarity_counts_only_the_pairs_its_mining_keeps() {
        let ms = |sp: &[f64], sn: &[f64]| {
            let (a, p, n) = tuple(sp, sn);
            let dist = Tensor::zeros([1, sp.len() as i64], (Kind::Double, Device::Cpu));
            let t = Tuples { a: &a, p: &p, n: &n, o: None, dist_m: &dist, distinct_p: None };
            loss(LossKind::MultiSimilarity, &t, &LossConfig::default()).double_value(&[])
        };
        // Every positive more similar than every negative by more than ε: no pair counts.
        assert_eq!(ms(&[0.9, 0.8], &[0.5, 0.6]), 0.0);
        // A negative within ε of the least similar positive counts, with that positive:
        // log(1 + e^(-α·0.8)) / α + log(1 + e^(β·0.75)) / β.
        let want =
            (1.0 + (-MS_ALPHA * 0.8f64).exp()).ln() / MS_ALPHA + (1.0 + (MS_BETA * 0.75f64).exp()).ln() / MS_BETA;
        let got = ms(&[0.9, 0.8], &[0.5, 0.75]);
        assert!((got - want).abs() < 1e-9, "{got} vs {want}");
    }
}
