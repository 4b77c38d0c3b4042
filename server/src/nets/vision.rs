//! The image encoder of a pixel prior (the paper's appendix, "Network architectures"): per
//! camera an independent ResNet-18 trained from scratch, its last feature map reduced to
//! keypoints by a spatial softmax, the views' keypoints concatenated.
//!
//! BatchNorm is replaced by GroupNorm (16 channels a group), as Diffusion Policy does for
//! its robomimic image encoders: the encoder then gives the same features for a state
//! whatever else is in the batch, which the frozen-feature replay relies on.
//!
//! Images arrive as uint8 `[N, H, W, C]` (how simulators and cameras give them); cropping
//! and scaling to `[-1, 1]` happen here, in float, only on the crop.

use rand::rngs::StdRng;
use rand::Rng;
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

/// Channels per GroupNorm group.
const CHANNELS_PER_GROUP: i64 = 16;

fn group_norm(p: nn::Path, channels: i64) -> nn::GroupNorm {
    nn::group_norm(
        p,
        (channels / CHANNELS_PER_GROUP).max(1),
        channels,
        Default::default(),
    )
}

fn conv(p: nn::Path, cin: i64, cout: i64, k: i64, stride: i64) -> nn::Conv2D {
    let cfg = nn::ConvConfig {
        stride,
        padding: k / 2,
        bias: false,
        ..Default::default()
    };
    nn::conv2d(p, cin, cout, k, cfg)
}

/// ResNet's basic block: two 3x3 convolutions with a residual, a 1x1 projection when the
/// shape changes.
#[derive(Debug)]
struct BasicBlock {
    conv1: nn::Conv2D,
    gn1: nn::GroupNorm,
    conv2: nn::Conv2D,
    gn2: nn::GroupNorm,
    down: Option<(nn::Conv2D, nn::GroupNorm)>,
}

impl BasicBlock {
    fn new(p: &nn::Path, cin: i64, cout: i64, stride: i64) -> Self {
        let down = (stride != 1 || cin != cout).then(|| {
            (
                conv(p / "down", cin, cout, 1, stride),
                group_norm(p / "down_gn", cout),
            )
        });
        Self {
            conv1: conv(p / "conv1", cin, cout, 3, stride),
            gn1: group_norm(p / "gn1", cout),
            conv2: conv(p / "conv2", cout, cout, 3, 1),
            gn2: group_norm(p / "gn2", cout),
            down,
        }
    }
}

impl Module for BasicBlock {
    fn forward(&self, x: &Tensor) -> Tensor {
        let h = x.apply(&self.conv1).apply(&self.gn1).relu();
        let h = h.apply(&self.conv2).apply(&self.gn2);
        let skip = match &self.down {
            Some((c, g)) => x.apply(c).apply(g),
            None => x.shallow_clone(),
        };
        (h + skip).relu()
    }
}

/// Expected image coordinates of `K` softmax-normalised maps: `[N, C, H, W]` -> `[N, 2K]`
/// (x then y per keypoint, each in `[-1, 1]`), after a 1x1 convolution from `C` to `K`
/// channels and a learned temperature (robomimic's `SpatialSoftmax`).
#[derive(Debug)]
struct SpatialSoftmax {
    to_keypoints: nn::Conv2D,
    log_temperature: Tensor,
}

impl SpatialSoftmax {
    fn new(p: &nn::Path, channels: i64, keypoints: i64) -> Self {
        Self {
            to_keypoints: nn::conv2d(p / "kp", channels, keypoints, 1, Default::default()),
            log_temperature: p.zeros("log_temperature", &[1]),
        }
    }
}

/// The keypoints of `maps` `[N, K, H, W]`: the softmax over each map's `H * W` positions of
/// `maps / temperature`, and the expected `(x, y)` under it, on a `[-1, 1]` grid ->
/// `[N, 2K]`.
pub fn soft_argmax(maps: &Tensor, temperature: &Tensor) -> Tensor {
    let (n, k, h, w) = maps
        .size4()
        .expect("soft_argmax takes [N, K, H, W]. This is a bug.");
    let opts = (maps.kind(), maps.device());
    let xs = Tensor::linspace(-1.0, 1.0, w, opts);
    let ys = Tensor::linspace(-1.0, 1.0, h, opts);
    let grid_x = xs.view([1, w]).expand([h, w], false).reshape([h * w]);
    let grid_y = ys.view([h, 1]).expand([h, w], false).reshape([h * w]);
    let p = (maps.reshape([n, k, h * w]) / temperature).softmax(-1, maps.kind());
    let ex = (&p * grid_x).sum_dim_intlist(-1, false, maps.kind());
    let ey = (&p * grid_y).sum_dim_intlist(-1, false, maps.kind());
    Tensor::stack(&[ex, ey], -1).reshape([n, 2 * k])
}

impl Module for SpatialSoftmax {
    fn forward(&self, x: &Tensor) -> Tensor {
        soft_argmax(&x.apply(&self.to_keypoints), &self.log_temperature.exp())
    }
}

/// One camera's ResNet-18 (`[2, 2, 2, 2]` basic blocks at widths `w, 2w, 4w, 8w`; the
/// torchvision network has `w = 64`) with a spatial-softmax head of `keypoints` points.
#[derive(Debug)]
pub struct ResNet18 {
    stem: nn::Conv2D,
    stem_gn: nn::GroupNorm,
    blocks: Vec<BasicBlock>,
    head: SpatialSoftmax,
}

impl ResNet18 {
    /// Builds the network under `p` for `channels`-channel images.
    pub fn new(p: &nn::Path, channels: i64, width: i64, keypoints: i64) -> Self {
        let mut blocks = Vec::with_capacity(8);
        let mut cin = width;
        for (stage, mult) in [1, 2, 4, 8].into_iter().enumerate() {
            let cout = width * mult;
            for b in 0..2 {
                let stride = if stage > 0 && b == 0 { 2 } else { 1 };
                blocks.push(BasicBlock::new(
                    &(p / format!("s{stage}b{b}")),
                    cin,
                    cout,
                    stride,
                ));
                cin = cout;
            }
        }
        Self {
            stem: conv(p / "stem", channels, width, 7, 2),
            stem_gn: group_norm(p / "stem_gn", width),
            blocks,
            head: SpatialSoftmax::new(&(p / "head"), cin, keypoints),
        }
    }
}

impl Module for ResNet18 {
    /// `[N, C, H, W]` in `[-1, 1]` -> keypoints `[N, 2K]`.
    fn forward(&self, x: &Tensor) -> Tensor {
        let h = x.apply(&self.stem).apply(&self.stem_gn).relu().max_pool2d(
            [3, 3],
            [2, 2],
            [1, 1],
            [1, 1],
            false,
        );
        let h = self.blocks.iter().fold(h, |h, b| h.apply(b));
        h.apply(&self.head)
    }
}

/// How an encoder crops its input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Crop {
    /// The centre `crop x crop` window (evaluation, acting and replay features).
    Center,
    /// A window at a uniformly random offset per image (pretraining's augmentation).
    Random,
}

/// Offsets `(top, left)` of a `crop`-sized window in an `h x w` image.
fn crop_offsets(h: i64, w: i64, crop: i64, mode: Crop, rng: &mut StdRng) -> (i64, i64) {
    match mode {
        Crop::Center => ((h - crop) / 2, (w - crop) / 2),
        Crop::Random => (
            rng.random_range(0..=h - crop),
            rng.random_range(0..=w - crop),
        ),
    }
}

/// uint8 images `[N, H, W, C]` -> float `[N, C, crop, crop]` scaled to `[-1, 1]`, each
/// image cropped as `mode` says (`crop` = `H` = `W` leaves them whole).
pub fn crop_images(images: &Tensor, crop: i64, mode: Crop, rng: &mut StdRng) -> Tensor {
    let (n, h, w, _) = images
        .size4()
        .expect("crop_images takes [N, H, W, C]. This is a bug.");
    let crops: Vec<Tensor> = match mode {
        Crop::Center => {
            let (top, left) = crop_offsets(h, w, crop, mode, rng);
            vec![images.narrow(1, top, crop).narrow(2, left, crop)]
        }
        Crop::Random => (0..n)
            .map(|i| {
                let (top, left) = crop_offsets(h, w, crop, mode, rng);
                images
                    .narrow(0, i, 1)
                    .narrow(1, top, crop)
                    .narrow(2, left, crop)
            })
            .collect(),
    };
    let x = Tensor::cat(&crops, 0).permute([0, 3, 1, 2]);
    x.to_kind(Kind::Float) / 127.5 - 1.0
}

/// Multi-view encoder: an independent [`ResNet18`] per camera; the views' keypoints
/// concatenated in camera order, `[N, cameras * 2 * keypoints]`.
#[derive(Debug)]
pub struct ImageEncoder {
    cameras: Vec<ResNet18>,
    crop: i64,
    keypoints: i64,
}

impl ImageEncoder {
    /// Builds one network per camera under `p / "cam{i}"`.
    pub fn new(
        p: &nn::Path,
        cameras: usize,
        channels: i64,
        width: i64,
        keypoints: i64,
        crop: i64,
    ) -> Self {
        Self {
            cameras: (0..cameras)
                .map(|i| ResNet18::new(&(p / format!("cam{i}")), channels, width, keypoints))
                .collect(),
            crop,
            keypoints,
        }
    }

    /// Features per state: `cameras * 2 * keypoints`.
    pub fn feature_dim(&self) -> usize {
        (self.cameras.len() as i64 * 2 * self.keypoints) as usize
    }

    /// `views[i]` uint8 `[N, H, W, C]` of camera `i` -> `[N, feature_dim]` f32 (computed in
    /// the dtype of the encoder's weights).
    pub fn encode(&self, views: &[Tensor], mode: Crop, rng: &mut StdRng) -> Tensor {
        assert_eq!(
            views.len(),
            self.cameras.len(),
            "one view per camera. This is a bug."
        );
        let feats: Vec<Tensor> = self
            .cameras
            .iter()
            .zip(views)
            .map(|(net, v)| {
                let x = crop_images(v, self.crop, mode, rng).to_kind(net.stem.ws.kind());
                x.apply(net).to_kind(Kind::Float)
            })
            .collect();
        Tensor::cat(&feats, 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use tch::{nn::VarStore, Device};

    fn images(n: i64, size: i64, seed: i64) -> Tensor {
        tch::manual_seed(seed);
        Tensor::randint(256, [n, size, size, 3], (Kind::Uint8, Device::Cpu))
    }

    #[test]
    fn soft_argmax_finds_a_peak() {
        // One sharp peak per map at known positions: the keypoint is its grid coordinate.
        let maps = Tensor::zeros([1, 2, 5, 9], (Kind::Float, Device::Cpu));
        let _ = maps.get(0).get(0).get(1).get(8).fill_(50.0); // x = +1, y = -0.5
        let _ = maps.get(0).get(1).get(4).get(0).fill_(50.0); // x = -1, y = +1
        let kp = soft_argmax(&maps, &Tensor::from(1.0f32));
        let got: Vec<f32> = Vec::try_from(kp.reshape([-1])).unwrap();
        let want = [1.0, -0.5, -1.0, 1.0];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-4, "{got:?} vs {want:?}");
        }
        // A flat map puts the keypoint at the centre.
        let flat = Tensor::zeros([3, 1, 4, 4], (Kind::Float, Device::Cpu));
        let c = soft_argmax(&flat, &Tensor::from(1.0f32));
        assert!(f64::try_from(c.abs().max()).unwrap() < 1e-6);
    }

    #[test]
    fn crops_scale_and_keep_pixels() {
        let img = images(4, 96, 0);
        let mut rng = StdRng::seed_from_u64(0);
        let c = crop_images(&img, 84, Crop::Center, &mut rng);
        assert_eq!(c.size(), [4, 3, 84, 84]);
        // Pixel (row 6, col 6) of image 1, channel 2, is the centre crop's (0, 0).
        let raw = i64::try_from(img.get(1).get(6).get(6).get(2)).unwrap() as f64;
        let got = f64::try_from(c.get(1).get(2).get(0).get(0)).unwrap();
        assert!((got - (raw / 127.5 - 1.0)).abs() < 1e-6);
        assert!(f64::try_from(c.max()).unwrap() <= 1.0);
        assert!(f64::try_from(c.min()).unwrap() >= -1.0);
        // Random crops differ between images and are reproducible from the seed.
        let a = crop_images(&img, 84, Crop::Random, &mut StdRng::seed_from_u64(3));
        let b = crop_images(&img, 84, Crop::Random, &mut StdRng::seed_from_u64(3));
        assert!(a.equal(&b));
        let offsets: Vec<_> = {
            let mut r = StdRng::seed_from_u64(3);
            (0..4)
                .map(|_| crop_offsets(96, 96, 84, Crop::Random, &mut r))
                .collect()
        };
        assert!(offsets.iter().any(|o| *o != offsets[0]), "{offsets:?}");
        assert!(offsets
            .iter()
            .all(|&(t, l)| (0..=12).contains(&t) && (0..=12).contains(&l)));
        // A full-size "crop" keeps the image.
        let whole = crop_images(&img, 96, Crop::Random, &mut rng);
        assert_eq!(whole.size(), [4, 3, 96, 96]);
    }

    #[test]
    fn encoder_shapes_gradients_and_batch_independence() {
        let vs = VarStore::new(Device::Cpu);
        tch::manual_seed(0);
        let enc = ImageEncoder::new(&(vs.root() / "enc"), 2, 3, 16, 8, 84);
        assert_eq!(enc.feature_dim(), 2 * 2 * 8);
        let views = [images(5, 96, 1), images(5, 96, 2)];
        let mut rng = StdRng::seed_from_u64(0);
        let f = enc.encode(&views, Crop::Center, &mut rng);
        assert_eq!(f.size(), [5, 32]);
        assert!(f64::try_from(f.abs().max()).unwrap() <= 1.0);
        // GroupNorm: a state's features do not depend on the rest of the batch.
        let one = enc.encode(
            &[views[0].narrow(0, 2, 1), views[1].narrow(0, 2, 1)],
            Crop::Center,
            &mut rng,
        );
        let diff = f64::try_from((one - f.narrow(0, 2, 1)).abs().max()).unwrap();
        assert!(diff < 1e-5, "batch-dependent features: {diff}");
        // Every parameter of both cameras gets a gradient.
        let loss = enc
            .encode(&views, Crop::Random, &mut rng)
            .square()
            .sum(Kind::Float);
        loss.backward();
        for (name, t) in vs.variables() {
            let g = t.grad();
            assert!(g.defined(), "{name} has no gradient");
            assert!(
                f64::try_from(g.abs().sum(Kind::Float)).unwrap() > 0.0,
                "{name}"
            );
        }
    }

    #[test]
    fn a_bf16_encoder_gives_the_f32_features_to_bf16_precision() {
        // The encoder lives in the prior's store, so `prior.precision = "bf16"` runs it in
        // bf16 (GroupNorm statistics and the spatial softmax's sums accumulate in f32
        // inside libtorch); its features come back f32. Emulated where the CPU has no bf16
        // units: this checks the numbers, not the speed.
        tch::manual_seed(0);
        let vs = VarStore::new(Device::Cpu);
        let enc = ImageEncoder::new(&(vs.root() / "enc"), 2, 3, 16, 16, 84);
        let mut half_vs = VarStore::new(Device::Cpu);
        let half = ImageEncoder::new(&(half_vs.root() / "enc"), 2, 3, 16, 16, 84);
        half_vs.copy(&vs).unwrap();
        half_vs.set_kind(Kind::BFloat16);
        let views = [images(8, 96, 4), images(8, 96, 5)];
        let mut rng = StdRng::seed_from_u64(0);
        let f32_feats = tch::no_grad(|| enc.encode(&views, Crop::Center, &mut rng));
        let bf16_feats = tch::no_grad(|| half.encode(&views, Crop::Center, &mut rng));
        assert_eq!(bf16_feats.kind(), Kind::Float);
        assert_eq!(bf16_feats.size(), f32_feats.size());
        let err = f64::try_from((&bf16_feats - &f32_feats).abs().max()).unwrap();
        let spread = f64::try_from(f32_feats.std(true)).unwrap();
        assert!(spread > 1e-3, "features do not vary: std {spread}");
        assert!(
            err < 0.05 && err < spread,
            "bf16 features off by {err} (f32 std {spread})"
        );
    }
}
