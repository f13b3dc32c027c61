//! The built-in synthetic world, a stand-in for Oxford RobotCar: a town, a route driven many
//! times under six conditions, and a renderer. Deterministic from a seed: the same seed gives the
//! same store, byte for byte.
//!
//! # Layout
//! - [`town`]: the road grid, buildings with persistent facades, and the route.
//! - [`World`]: traversals (condition, role, lane offset, speed, exposure) and every image's pose,
//!   GPS-noisy position and split; train and test regions are geographically disjoint.
//! - [`render`]: the ray-casting renderer.
//! - [`synth`]: writing a world into a store, in parallel, resumable.

pub mod hash;
pub mod render;
pub mod synth;
pub mod town;

use quarry_store::Split;

use crate::hash::{gauss, hash3, noise1, unit};
use crate::town::Town;

/// Capture conditions, in the id order stored in the manifest.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Condition {
    /// Overcast day: the reference condition.
    Overcast = 0,
    /// Low sun: hard shading, glare, warm cast.
    Sun = 1,
    /// Night: darkness, headlights, street lamps, lit windows, sensor noise.
    Night = 2,
    /// Rain: dim, blue cast, fog, wet road, streaks.
    Rain = 3,
    /// Snow: white ground and ledges, low contrast, fog.
    Snow = 4,
    /// Roadworks: overcast light with barriers, dug-up road and scaffolding.
    Roadworks = 5,
}

impl Condition {
    /// All conditions in id order.
    pub const ALL: [Condition; 6] =
        [Condition::Overcast, Condition::Sun, Condition::Night, Condition::Rain, Condition::Snow, Condition::Roadworks];

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        ["overcast", "sun", "night", "rain", "snow", "roadworks"][self as usize]
    }
}

/// What a traversal is used for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// Overcast; its test-region images are the retrieval database, its train-region images
    /// define the epoch (one anchor per metre) and are trained on.
    Reference,
    /// Set aside for evaluation: test-region images are queries, the rest is never trained on.
    Query,
    /// Training traversal: train-region images are trained on, test-region ones held out.
    Train,
}

impl Role {
    /// Tag stored with the sequence in the manifest.
    pub fn tag(self) -> &'static str {
        match self {
            Role::Reference => "reference",
            Role::Query => "query",
            Role::Train => "train",
        }
    }
}

/// One drive along the route.
#[derive(Clone, Debug)]
pub struct Traversal {
    /// Sequence id.
    pub id: u32,
    /// Condition.
    pub condition: Condition,
    /// Role.
    pub role: Role,
    /// Lateral offset from the road centre line to the left, metres (driving on the left, as in Oxford).
    pub lane: f32,
    /// Mean spacing between images, metres.
    pub spacing: f32,
    /// Camera exposure gain.
    pub exposure: f32,
    /// Sun azimuth, radians.
    pub sun_azimuth: f32,
    /// Start time, µs.
    pub start_us: i64,
    /// Seed of everything per-traversal.
    pub seed: u64,
}

/// One image: where the camera really was and what GPS says.
#[derive(Clone, Copy, Debug)]
pub struct Pose {
    /// Global image id (index in the store).
    pub image_id: u64,
    /// Traversal id.
    pub traversal: u32,
    /// Arc length along the route, metres.
    pub route_s: f32,
    /// True position and heading (used for rendering).
    pub true_x: f32,
    /// True northing.
    pub true_y: f32,
    /// True heading, radians.
    pub true_yaw: f32,
    /// Measured (GPS/INS) easting, metres: what the store records.
    pub x: f64,
    /// Measured northing.
    pub y: f64,
    /// Measured heading.
    pub yaw: f64,
    /// Timestamp, µs.
    pub t_us: i64,
    /// Split.
    pub split: Split,
}

/// Size presets of `quarry synth`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Preset {
    /// About 2k images, for tests.
    Tiny,
    /// About 50k images, for the demo.
    Small,
    /// 1M+ images, RobotCar scale.
    Full,
}

impl Preset {
    /// Target image count.
    pub fn images(self) -> u64 {
        match self {
            Preset::Tiny => 2_000,
            Preset::Small => 50_000,
            Preset::Full => 1_050_000,
        }
    }
}

/// Settings of a world.
#[derive(Clone, Debug)]
pub struct WorldConfig {
    /// Seed of everything.
    pub seed: u64,
    /// Approximate number of images.
    pub images: u64,
    /// Standard deviation of the slowly drifting GPS error, metres.
    pub gps_sigma: f32,
    /// Camera (image size and optics).
    pub camera: render::Camera,
}

impl WorldConfig {
    /// A world of about `images` images with default noise and camera.
    pub fn new(seed: u64, images: u64) -> Self {
        Self { seed, images, gps_sigma: 1.0, camera: render::Camera::default() }
    }
}

/// Route points are tracked this far apart when measuring length and regions, metres.
const ROUTE_STEP: f32 = 1.0;
/// Half the road width: lane offsets stay within it.
const ROAD_HALF: f32 = town::ROAD_WIDTH / 2.0;
/// Half-width of the buffer between the train and test regions, metres: train and test images
/// are at least 2 × this = r2 (25 m) apart, so no test image is a positive of a train image.
pub const REGION_GAP: f32 = 12.5;

/// The generated world: town, traversals and all poses.
pub struct World {
    /// Settings it was made from.
    pub config: WorldConfig,
    /// Static scene.
    pub town: Town,
    /// Traversals by id.
    pub traversals: Vec<Traversal>,
    /// Every image, in id order (grouped by traversal).
    pub poses: Vec<Pose>,
    /// Cumulative arc length at each route vertex.
    route_cum: Vec<f32>,
    /// Easting where the test region begins (plus [`REGION_GAP`]).
    pub split_x: f32,
}

impl World {
    /// Generates the world (poses only; pixels are rendered on demand).
    pub fn generate(config: WorldConfig) -> Self {
        let n = config.images.max(100) as f32;
        let route_len = 8.0 * n.sqrt();
        let town = Town::generate(config.seed, route_len);
        let mut route_cum = vec![0.0];
        for w in town.route.windows(2) {
            let l = ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt();
            route_cum.push(route_cum.last().unwrap() + l);
        }
        let total = *route_cum.last().unwrap();
        let n_trav = ((n.sqrt() / 8.0).ceil() as usize).max(12);
        let spacing = total * n_trav as f32 / n;
        // The test region is the eastern part of the town holding about a quarter of the route.
        let mut xs: Vec<f32> = (0..(total / ROUTE_STEP) as usize)
            .map(|k| point_at(&town.route, &route_cum, k as f32 * ROUTE_STEP)[0])
            .collect();
        xs.sort_by(f32::total_cmp);
        // split_x + gap is the easting above which a quarter of the route lies.
        let split_x = xs[xs.len() * 3 / 4] - REGION_GAP - ROAD_HALF;
        let queries = [Condition::Sun, Condition::Night, Condition::Rain, Condition::Snow, Condition::Roadworks];
        let traversals: Vec<Traversal> = (0..n_trav)
            .map(|i| {
                let seed = hash3(config.seed, i as u64, 0x7A);
                let (role, condition) = match i {
                    0 => (Role::Reference, Condition::Overcast),
                    1..=5 => (Role::Query, queries[i - 1]),
                    _ => (Role::Train, Condition::ALL[(i - 6) % 6]),
                };
                Traversal {
                    id: i as u32,
                    condition,
                    role,
                    lane: 2.0 + 2.5 * unit(hash3(seed, 1, 0)),
                    spacing: spacing * (0.85 + 0.3 * unit(hash3(seed, 2, 0))),
                    exposure: 0.9 + 0.2 * unit(hash3(seed, 3, 0)),
                    sun_azimuth: std::f32::consts::TAU * unit(hash3(seed, 4, 0)),
                    start_us: i as i64 * 86_400_000_000 + (unit(hash3(seed, 5, 0)) * 3.6e9) as i64,
                    seed,
                }
            })
            .collect();
        let mut world = World { config, town, traversals, poses: Vec::new(), route_cum, split_x };
        world.poses = world.make_poses();
        world
    }

    fn make_poses(&self) -> Vec<Pose> {
        let total = *self.route_cum.last().unwrap();
        let mut poses = Vec::with_capacity(self.config.images as usize + 1024);
        for tr in &self.traversals {
            let mut s = unit(hash3(tr.seed, 6, 0)) * tr.spacing;
            let mut k = 0u64;
            while s < total {
                let (tx, ty, tyaw) = self.drive(tr, s);
                let gps = self.config.gps_sigma;
                let ex = gps * 2.0 * (noise1(tr.seed ^ 1, s / 40.0) - 0.5) + 0.2 * gauss(hash3(tr.seed, k, 1));
                let ey = gps * 2.0 * (noise1(tr.seed ^ 2, s / 40.0) - 0.5) + 0.2 * gauss(hash3(tr.seed, k, 2));
                let eyaw = 0.02 * gauss(hash3(tr.seed, k, 3));
                let in_test = tx > self.split_x + REGION_GAP;
                let in_train = tx < self.split_x - REGION_GAP;
                let split = match (tr.role, in_train, in_test) {
                    (Role::Reference, _, true) => Split::Reference,
                    (Role::Query, _, true) => Split::Query,
                    (Role::Train, _, true) => Split::Test,
                    (Role::Reference | Role::Train, true, _) => Split::Train,
                    _ => Split::Val,
                };
                poses.push(Pose {
                    image_id: poses.len() as u64,
                    traversal: tr.id,
                    route_s: s,
                    true_x: tx,
                    true_y: ty,
                    true_yaw: tyaw,
                    x: (tx + ex) as f64,
                    y: (ty + ey) as f64,
                    yaw: wrap(tyaw + eyaw) as f64,
                    t_us: tr.start_us + (s / 8.0 * 1e6) as i64,
                    split,
                });
                // Speed changes: spacing varies smoothly along the route.
                s += tr.spacing * (0.6 + 0.8 * noise1(tr.seed ^ 3, s / 35.0));
                k += 1;
            }
        }
        poses
    }

    /// True pose at arc length `s` of a traversal: the lane offset is blended around corners.
    fn drive(&self, tr: &Traversal, s: f32) -> (f32, f32, f32) {
        let r = &self.town.route;
        let c = &self.route_cum;
        let p = point_at(r, c, s);
        let n0 = normal_at(r, c, s - 5.0);
        let n1 = normal_at(r, c, s + 5.0);
        let mut n = [n0[0] + n1[0], n0[1] + n1[1]];
        let len = (n[0] * n[0] + n[1] * n[1]).sqrt().max(1e-3);
        n = [n[0] / len, n[1] / len];
        let drift = 0.5 * (noise1(tr.seed ^ 4, s / 25.0) - 0.5);
        let off = tr.lane + drift;
        let pos = [p[0] + n[0] * off, p[1] + n[1] * off];
        let a = point_at(r, c, s - 1.5);
        let b = point_at(r, c, s + 1.5);
        let yaw = (b[1] - a[1]).atan2(b[0] - a[0]);
        (pos[0], pos[1], yaw)
    }

    /// Condition name of an id.
    pub fn condition_names() -> Vec<String> {
        Condition::ALL.iter().map(|c| c.name().to_string()).collect()
    }

    /// Length of the route, metres.
    pub fn route_length(&self) -> f32 {
        *self.route_cum.last().unwrap()
    }
}

/// Point on a closed polyline at arc length `s` (wrapped).
fn point_at(route: &[[f32; 2]], cum: &[f32], s: f32) -> [f32; 2] {
    let total = *cum.last().unwrap();
    let s = s.rem_euclid(total);
    let i = match cum.binary_search_by(|v| v.total_cmp(&s)) {
        Ok(i) => i.min(route.len() - 2),
        Err(i) => i - 1,
    };
    let seg = (cum[i + 1] - cum[i]).max(1e-6);
    let t = (s - cum[i]) / seg;
    [route[i][0] + (route[i + 1][0] - route[i][0]) * t, route[i][1] + (route[i + 1][1] - route[i][1]) * t]
}

/// Left normal of the polyline at arc length `s`.
fn normal_at(route: &[[f32; 2]], cum: &[f32], s: f32) -> [f32; 2] {
    let a = point_at(route, cum, s - 0.5);
    let b = point_at(route, cum, s + 0.5);
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let l = (dx * dx + dy * dy).sqrt().max(1e-6);
    [-dy / l, dx / l]
}

/// Wraps an angle to (-π, π].
pub fn wrap(a: f32) -> f32 {
    let t = std::f32::consts::TAU;
    let mut x = a.rem_euclid(t);
    if x > std::f32::consts::PI {
        x -= t;
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiny_world_has_about_2k_images_and_all_roles() {
        let w = World::generate(WorldConfig::new(1, Preset::Tiny.images()));
        assert!((1500..2600).contains(&w.poses.len()), "{}", w.poses.len());
        for s in Split::ALL {
            assert!(w.poses.iter().any(|p| p.split == s), "no {s:?} images");
        }
        for c in Condition::ALL {
            assert!(w
                .poses
                .iter()
                .any(|p| w.traversals[p.traversal as usize].condition == c && p.split == Split::Train));
        }
    }

    #[test]
    fn train_and_test_regions_are_disjoint() {
        let w = World::generate(WorldConfig::new(3, 5000));
        let eval: Vec<&Pose> =
            w.poses.iter().filter(|p| matches!(p.split, Split::Test | Split::Query | Split::Reference)).collect();
        let min_eval_x = eval.iter().map(|p| p.true_x).fold(f32::INFINITY, f32::min);
        let max_train_x =
            w.poses.iter().filter(|p| p.split == Split::Train).map(|p| p.true_x).fold(f32::NEG_INFINITY, f32::max);
        assert!(min_eval_x - max_train_x > 2.0 * REGION_GAP - 1.0, "{min_eval_x} vs {max_train_x}");
        assert!(!eval.is_empty());
    }

    #[test]
    fn a_swapped_render_changes_only_the_parts_it_swaps() {
        use render::LookPart;
        let w = World::generate(WorldConfig::new(4, Preset::Tiny.images()));
        let pose = w.poses.iter().find(|p| w.traversals[p.traversal as usize].condition == Condition::Rain).unwrap();
        let plain = w.render(pose);
        // Nothing swapped, or every part swapped with the traversal's own condition: the same image.
        assert_eq!(w.render_swapped(pose, Condition::Overcast, &[]).pixels, plain.pixels);
        assert_eq!(w.render_swapped(pose, Condition::Rain, &LookPart::ALL).pixels, plain.pixels);
        let mean_abs = |a: &[u8], b: &[u8]| {
            a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).abs()).sum::<f64>() / a.len() as f64
        };
        // Each of rain's parts differs from overcast's, and swapping it changes the image.
        for part in LookPart::ALL {
            let swapped = w.render_swapped(pose, Condition::Overcast, &[part]);
            assert!(mean_abs(&swapped.pixels, &plain.pixels) > 0.05, "{}: unchanged", part.name());
        }
        // Rain with every part of overcast's look is the overcast render of the same pose.
        let mut over = w.traversals[pose.traversal as usize].clone();
        over.condition = Condition::Overcast;
        let mut want = quarry_store::RgbImage::new(plain.width, plain.height);
        render::render(&w.town, &over, pose, &w.config.camera, &mut want);
        let all = w.render_swapped(pose, Condition::Overcast, &LookPart::ALL);
        assert_eq!(all.pixels, want.pixels, "every part swapped: the overcast render of the same pose");
    }

    #[test]
    fn same_seed_same_poses() {
        let a = World::generate(WorldConfig::new(9, 3000));
        let b = World::generate(WorldConfig::new(9, 3000));
        assert_eq!(a.poses.len(), b.poses.len());
        assert!(a.poses.iter().zip(&b.poses).all(|(p, q)| p.x == q.x && p.yaw == q.yaw && p.split == q.split));
        let c = World::generate(WorldConfig::new(10, 3000));
        assert!(a.poses.len() != c.poses.len() || a.poses[10].x != c.poses[10].x);
    }
}
