//! The networks: VGG16 cropped after conv5_3 (no final ReLU) + NetVLAD, the paper's flattened
//! VGG16 variant, and a small CNN + NetVLAD that trains on two CPU cores. Parameter names
//! follow torchvision's VGG16 (`features.<i>.weight`), so ImageNet weights exported from
//! python torch load directly.

use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

/// Which network.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Arch {
    /// VGG16 to conv5_3 + NetVLAD (64 clusters × 512 = 32,768-d).
    Vgg16Netvlad,
    /// VGG16 to conv5_3, flattened (input centre-cropped/scaled to 180 × 240: 11 × 15 × 512).
    Vgg16Flat,
    /// conv 3-32-64-64-64 (|·| after the first) with two max-pools at quarter resolution, each
    /// image standardised, + NetVLAD (64 × 64 = 4096-d).
    Small,
    /// The small CNN with a ReLU after its first conv instead of |·| (the same parameters): the
    /// ablation of the |·| layer.
    SmallRelu,
}

impl Arch {
    /// Parses the CLI/spec name.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "vgg16-netvlad" => Some(Self::Vgg16Netvlad),
            "vgg16-flat" => Some(Self::Vgg16Flat),
            "small" => Some(Self::Small),
            "small-relu" => Some(Self::SmallRelu),
            _ => None,
        }
    }

    /// The CLI/spec name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Vgg16Netvlad => "vgg16-netvlad",
            Self::Vgg16Flat => "vgg16-flat",
            Self::Small => "small",
            Self::SmallRelu => "small-relu",
        }
    }

    /// The CLI/spec names, for error messages.
    pub const NAMES: &'static str = "small, small-relu, vgg16-netvlad or vgg16-flat";
}

/// NetVLAD clusters.
pub const CLUSTERS: i64 = 64;

/// torchvision's VGG16 `features` up to conv5_3: (index, in, out) of each conv; max-pools sit
/// at indices 4, 9, 16, 23; ReLUs follow every conv but the last.
pub const VGG16_CONVS: [(usize, i64, i64); 13] = [
    (0, 3, 64),
    (2, 64, 64),
    (5, 64, 128),
    (7, 128, 128),
    (10, 128, 256),
    (12, 256, 256),
    (14, 256, 256),
    (17, 256, 512),
    (19, 512, 512),
    (21, 512, 512),
    (24, 512, 512),
    (26, 512, 512),
    (28, 512, 512),
];
const VGG16_POOL_AFTER: [usize; 4] = [2, 7, 14, 21];

/// The small CNN's convs (same naming scheme): pools after indices 0 and 2.
const SMALL_CONVS: [(usize, i64, i64); 4] = [(0, 3, 32), (3, 32, 64), (6, 64, 64), (8, 64, 64)];
const SMALL_POOL_AFTER: [usize; 2] = [0, 3];

/// A conv stack (VGG-style 3 × 3, padding 1) with ReLUs and max-pools, no ReLU after the last.
#[derive(Debug)]
struct ConvStack {
    convs: Vec<(usize, nn::Conv2D)>,
    pool_after: Vec<usize>,
    /// Rectify the first conv with |·| instead of a ReLU (the small CNN): its filters then
    /// answer edges of either contrast polarity alike, as lit windows at night against dark
    /// glass by day, a dark sky against a bright one, a white road under snow.
    abs_first: bool,
}

impl ConvStack {
    fn new(p: &nn::Path<'_>, convs: &[(usize, i64, i64)], pool_after: &[usize]) -> Self {
        let cfg = nn::ConvConfig { padding: 1, ..Default::default() };
        let convs =
            convs.iter().map(|&(i, cin, cout)| (i, nn::conv2d(p / "features" / i, cin, cout, 3, cfg))).collect();
        Self { convs, pool_after: pool_after.to_vec(), abs_first: false }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let mut x = x.shallow_clone();
        let last = self.convs.len() - 1;
        for (k, (i, conv)) in self.convs.iter().enumerate() {
            x = conv.forward(&x);
            if k == 0 && self.abs_first {
                x = x.abs();
            } else if k != last {
                x = x.relu();
            }
            if self.pool_after.contains(i) {
                x = x.max_pool2d_default(2);
            }
        }
        x
    }

    /// The first conv's rectified response (|·| or ReLU), before any pool.
    fn first(&self, x: &Tensor) -> Tensor {
        let y = self.convs[0].1.forward(x);
        if self.abs_first {
            y.abs()
        } else {
            y.relu()
        }
    }
}

/// NetVLAD: soft-assignment of L2-normalised local descriptors to K centroids, residual sums,
/// intra-normalisation, flattening, L2-normalisation.
#[derive(Debug)]
pub struct NetVlad {
    assign: nn::Conv2D,
    centroids: Tensor,
}

fn l2n(x: &Tensor, dim: i64) -> Tensor {
    x / x.norm_scalaropt_dim(2, [dim], true).clamp_min(1e-12)
}

impl NetVlad {
    /// K clusters over D-dimensional local features; centroids random unit vectors, assignment
    /// initialised as the soft nearest centroid (weights 2αc, bias −α‖c‖², α = 10).
    pub fn new(p: &nn::Path<'_>, d: i64, k: i64) -> Self {
        let mut centroids = p.var("centroids", &[k, d], nn::Init::Randn { mean: 0.0, stdev: 1.0 });
        tch::no_grad(|| {
            let unit = l2n(&centroids, 1);
            centroids.copy_(&unit);
        });
        let cfg = nn::ConvConfig { bias: true, ..Default::default() };
        let mut assign = nn::conv2d(p / "assign", d, k, 1, cfg);
        tch::no_grad(|| {
            let alpha = 10.0;
            assign.ws.copy_(&(&centroids * (2.0 * alpha)).view([k, d, 1, 1]));
            if let Some(b) = assign.bs.as_mut() {
                b.copy_(&(centroids.square().sum_dim_intlist(1i64, false, Kind::Float) * -alpha));
            }
        });
        Self { assign, centroids }
    }

    /// (B, D, H, W) → (B, K·D).
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let x = l2n(x, 1);
        let b = x.size()[0];
        let a = self.assign.forward(&x).flatten(2, 3).softmax(1, Kind::Float); // (B, K, N)
        let xf = x.flatten(2, 3); // (B, D, N)
        let weighted = a.bmm(&xf.transpose(1, 2)); // (B, K, D)
        let mass = a.sum_dim_intlist(2i64, true, Kind::Float); // (B, K, 1)
        let vlad = weighted - mass * self.centroids.unsqueeze(0);
        let vlad = l2n(&vlad, 2).reshape([b, -1]);
        l2n(&vlad, 1)
    }
}

/// A network's make-up (`Network::layout`): enough to rebuild it in PyTorch and load its
/// weights, which are already in torchvision's naming.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Layout {
    /// Architecture name (`Arch::name`).
    pub arch: &'static str,
    /// (torchvision index, in, out) of each 3 × 3 conv (padding 1), under `features.<index>`.
    pub convs: Vec<(usize, i64, i64)>,
    /// Indices of the convs a 2 × 2 max-pool follows.
    pub pool_after: Vec<usize>,
    /// |·| after the first conv instead of a ReLU; ReLUs follow every other conv but the last.
    pub abs_first: bool,
    /// NetVLAD clusters (`netvlad.centroids`, `netvlad.assign`), None: flattened and L2-normalised.
    pub netvlad_clusters: Option<i64>,
    /// Descriptor size.
    pub descriptor_dim: i64,
    /// The input's preparation from u8 NHWC RGB: `imagenet` (/255, ImageNet mean and std),
    /// `imagenet-180x240` (then bilinear to 180 × 240 unless already), `quarter-standardised`
    /// (then 4 × 4 average pooling and each image standardised per channel, std clamped at 1e-3).
    pub preprocess: &'static str,
    /// ImageNet mean, RGB.
    pub mean: [f32; 3],
    /// ImageNet std, RGB.
    pub std: [f32; 3],
}

/// A network with its parameters.
pub struct Network {
    /// The parameters (names in torchvision's scheme; NetVLAD under `netvlad.`).
    pub vs: nn::VarStore,
    /// Which network.
    pub arch: Arch,
    body: ConvStack,
    vlad: Option<NetVlad>,
    mean: Tensor,
    std: Tensor,
}

impl Network {
    /// A randomly initialised network on `device` (seeded by the caller via `tch::manual_seed`).
    pub fn new(arch: Arch, device: Device) -> Self {
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let (body, vlad) = match arch {
            Arch::Vgg16Netvlad => (
                ConvStack::new(&root, &VGG16_CONVS, &VGG16_POOL_AFTER),
                Some(NetVlad::new(&(&root / "netvlad"), 512, CLUSTERS)),
            ),
            Arch::Vgg16Flat => (ConvStack::new(&root, &VGG16_CONVS, &VGG16_POOL_AFTER), None),
            Arch::Small | Arch::SmallRelu => (
                ConvStack { abs_first: arch == Arch::Small, ..ConvStack::new(&root, &SMALL_CONVS, &SMALL_POOL_AFTER) },
                Some(NetVlad::new(&(&root / "netvlad"), 64, CLUSTERS)),
            ),
        };
        // ImageNet statistics, as torchvision's VGG16 expects.
        let mean = Tensor::from_slice(&[0.485f32, 0.456, 0.406]).view([1, 3, 1, 1]).to_device(device);
        let std = Tensor::from_slice(&[0.229f32, 0.224, 0.225]).view([1, 3, 1, 1]).to_device(device);
        Self { vs, arch, body, vlad, mean, std }
    }

    /// Device of the parameters.
    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// u8 HWC images (N, H, W, 3), on any device, to the network's normalised f32 NCHW input,
    /// as tensor ops on the network's device.
    pub fn preprocess(&self, images: &Tensor) -> Tensor {
        let x = images.to_device(self.device()).permute([0, 3, 1, 2]).to_kind(Kind::Float) / 255.0;
        let x = (x - &self.mean) / &self.std;
        match self.arch {
            // Quarter resolution (60 × 45 from 240 × 180): the small CNN is the CPU-sized
            // network, and on 2 cores this takes 3.0-3.5× the steps of half resolution in the
            // same time, which retrieval gained more from (sun, snow) than it lost in detail. Each
            // image is also standardised per channel (zero mean, unit variance): a from-scratch
            // network gets invariance to global brightness and contrast (night, snow, low sun).
            Arch::Small | Arch::SmallRelu => {
                let x = x.avg_pool2d_default(4);
                let mean = x.mean_dim([2i64, 3].as_slice(), true, Kind::Float);
                let std = x.std_dim([2i64, 3].as_slice(), true, true).clamp_min(1e-3);
                (x - mean) / std
            }
            Arch::Vgg16Flat => {
                let (h, w) = (x.size()[2], x.size()[3]);
                if (h, w) == (180, 240) {
                    x
                } else {
                    x.upsample_bilinear2d([180, 240], false, None, None)
                }
            }
            Arch::Vgg16Netvlad => x,
        }
    }

    /// The conv stack's output on preprocessed input (for the torchvision comparison).
    pub fn features(&self, x: &Tensor) -> Tensor {
        self.body.forward(x)
    }

    /// The first layer's rectified response to [`Network::preprocess`]ed input (N, C, H, W): what
    /// the rest of the network sees of an image, for the diagnostics.
    pub fn first_layer(&self, x: &Tensor) -> Tensor {
        self.body.first(x)
    }

    /// Global descriptors (N, dim), L2-normalised, from u8 HWC images.
    pub fn forward(&self, images: &Tensor) -> Tensor {
        self.forward_preprocessed(&self.preprocess(images))
    }

    /// Global descriptors from [`Network::preprocess`]ed input.
    pub fn forward_preprocessed(&self, x: &Tensor) -> Tensor {
        let f = self.body.forward(x);
        match &self.vlad {
            Some(v) => v.forward(&f),
            None => l2n(&f.flatten(1, 3), 1),
        }
    }

    /// Descriptor size (fixed: NetVLAD's is independent of the input size, the flattened variant
    /// rescales its input to 180 × 240).
    pub fn dim(&self) -> i64 {
        match self.arch {
            Arch::Vgg16Netvlad => CLUSTERS * 512,
            Arch::Small | Arch::SmallRelu => CLUSTERS * 64,
            Arch::Vgg16Flat => 11 * 15 * 512,
        }
    }

    /// What this network is made of, for rebuilding it outside quarry (`quarry export`).
    pub fn layout(&self) -> Layout {
        Layout {
            arch: self.arch.name(),
            convs: self.body.convs.iter().map(|(i, c)| (*i, c.ws.size()[1], c.ws.size()[0])).collect(),
            pool_after: self.body.pool_after.clone(),
            abs_first: self.body.abs_first,
            netvlad_clusters: self.vlad.as_ref().map(|v| v.centroids.size()[0]),
            descriptor_dim: self.dim(),
            preprocess: match self.arch {
                Arch::Small | Arch::SmallRelu => "quarter-standardised",
                Arch::Vgg16Flat => "imagenet-180x240",
                Arch::Vgg16Netvlad => "imagenet",
            },
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
        }
    }

    /// Loads weights in torchvision naming from a safetensors file; returns the names of this
    /// network's parameters the file did not have (they keep their initialisation).
    pub fn load_weights(&mut self, path: &std::path::Path) -> Result<Vec<String>, tch::TchError> {
        self.vs.load_partial(path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_abs_first_layer_answers_both_contrast_polarities_alike() {
        tch::manual_seed(5);
        let vs = nn::VarStore::new(Device::Cpu);
        let mut stack = ConvStack::new(&vs.root(), &[(0, 3, 8), (2, 8, 4)], &[0]);
        tch::no_grad(|| {
            for (_, c) in &mut stack.convs {
                let _ = c.bs.as_mut().unwrap().zero_();
            }
        });
        let x = Tensor::randn([2, 3, 12, 16], (Kind::Float, Device::Cpu));
        let gap = |s: &ConvStack| (s.forward(&x) - s.forward(&-&x)).abs().max().double_value(&[]);
        assert!(gap(&stack) > 1e-3, "a ReLU stack tells x from -x");
        stack.abs_first = true;
        assert!(gap(&stack) < 1e-5, "with |·| first, -x looks like x");
    }

    #[test]
    fn the_relu_small_cnn_has_the_small_cnns_parameters_and_tells_contrast_polarities_apart() {
        assert_eq!(Arch::parse("small-relu"), Some(Arch::SmallRelu));
        assert_eq!(Arch::SmallRelu.name(), "small-relu");
        tch::manual_seed(3);
        let (abs, relu) = (Network::new(Arch::Small, Device::Cpu), Network::new(Arch::SmallRelu, Device::Cpu));
        let names = |n: &Network| {
            let mut v: Vec<(String, Vec<i64>)> = n.vs.variables().into_iter().map(|(k, t)| (k, t.size())).collect();
            v.sort();
            v
        };
        assert_eq!(names(&abs), names(&relu), "the same parameters: checkpoints are interchangeable");
        assert_eq!(relu.dim(), abs.dim());
        let x = Tensor::randn([2, 3, 45, 60], (Kind::Float, Device::Cpu));
        let first = |n: &Network, x: &Tensor| n.first_layer(x);
        let gap = |n: &Network| (first(n, &x) - first(n, &-&x)).abs().max().double_value(&[]);
        assert!(gap(&abs) < 1e-5, "|·|: -x looks like x");
        assert!(gap(&relu) > 1e-3, "ReLU: -x does not");
    }
}
