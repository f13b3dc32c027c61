//! A 2.5-D ray-casting renderer: what a forward camera on the car sees at a pose.
//!
//! Content is decided by place (buildings, facades, landmarks, lamps, lane markings, the skyline of
//! buildings behind buildings) and appearance by condition (light, colour cast, sky, fog, glare,
//! snow, night with headlights and lit windows, roadworks barriers and scaffolding) and by
//! per-image occluders (cars). Every random choice is a hash of ids, so images render independently.

use std::f32::consts::PI;

use quarry_store::RgbImage;

use crate::hash::{approx_gauss, hash3, mix, noise1, unit};
use crate::town::{Building, Town, BLOCK_PITCH, CELL, ROAD_WIDTH};
use crate::{Condition, Pose, Traversal};

/// Camera intrinsics.
#[derive(Clone, Copy, Debug)]
pub struct Camera {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Horizontal field of view, degrees (RobotCar's Bumblebee centre camera: about 66°).
    pub fov_deg: f32,
    /// Camera height above the road, metres.
    pub height_m: f32,
}

impl Default for Camera {
    fn default() -> Self {
        Self { width: 240, height: 180, fov_deg: 66.0, height_m: 1.6 }
    }
}

const MAX_DIST: f32 = 160.0;
const MAX_HITS: usize = 4;

/// Appearance parameters of one traversal.
struct Look {
    ambient: f32,
    diffuse: f32,
    sun: [f32; 3],
    sky_hor: [f32; 3],
    sky_top: [f32; 3],
    fog: [f32; 3],
    fog_dist: f32,
    tint: [f32; 3],
    noise: f32,
    /// A darker road with a sheen of the sky (rain).
    wet_road: bool,
    /// Light streaks over the frame (rain).
    streaks: bool,
    condition: Condition,
}

/// A part of a condition's look, swapped by [`render_swapped`] for counterfactual renders: which
/// of a condition's parts a network keys on (`quarry look --counterfactual`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LookPart {
    /// Ambient and diffuse light and the light's direction (how strongly facades are shaded).
    Light,
    /// Sky colours.
    Sky,
    /// Fog colour and distance.
    Fog,
    /// The road's wet sheen.
    Road,
    /// Colour cast.
    Tint,
    /// Sensor noise.
    Noise,
    /// Streaks over the frame.
    Streaks,
}

impl LookPart {
    /// Every part, in order.
    pub const ALL: [LookPart; 7] =
        [Self::Light, Self::Sky, Self::Fog, Self::Road, Self::Tint, Self::Noise, Self::Streaks];

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        ["light", "sky", "fog", "road", "tint", "noise", "streaks"][self as usize]
    }
}

impl Look {
    fn new(tr: &Traversal) -> Self {
        let h = tr.seed;
        let az = tr.sun_azimuth;
        // Low sun for the sun condition (long shadows over streets and lower floors); higher,
        // hazier sun for the summer roadworks.
        let elev: f32 = match tr.condition {
            Condition::Sun => 6.0 + 14.0 * unit(hash3(h, 1, 7)),
            _ => 25.0 + 25.0 * unit(hash3(h, 1, 7)),
        }
        .to_radians();
        let sun = [az.cos() * elev.cos(), az.sin() * elev.cos(), elev.sin()];
        let jitter = |k: u64| 0.94 + 0.12 * unit(hash3(h, k, 3));
        let mut look = match tr.condition {
            Condition::Overcast => Look {
                ambient: 0.78,
                diffuse: 0.22,
                sun: [0.3, 0.4, 0.866],
                sky_hor: [0.80, 0.81, 0.83],
                sky_top: [0.62, 0.64, 0.68],
                fog: [0.75, 0.76, 0.78],
                fog_dist: 400.0,
                tint: [1.0, 1.0, 1.0],
                noise: 0.012,
                wet_road: false,
                streaks: false,
                condition: tr.condition,
            },
            Condition::Roadworks => Look {
                // A hazy summer day with works on the street.
                ambient: 0.62,
                diffuse: 0.45,
                sun,
                sky_hor: [0.82, 0.85, 0.88],
                sky_top: [0.55, 0.65, 0.80],
                fog: [0.80, 0.82, 0.85],
                fog_dist: 250.0,
                tint: [1.05, 1.03, 0.92],
                noise: 0.012,
                wet_road: false,
                streaks: false,
                condition: tr.condition,
            },
            Condition::Sun => Look {
                // Hard light: deep shadows, sunlit faces near clipping, a warm evening cast.
                ambient: 0.28,
                diffuse: 1.35,
                sun,
                sky_hor: [0.95, 0.85, 0.65],
                sky_top: [0.25, 0.45, 0.85],
                fog: [0.95, 0.85, 0.7],
                fog_dist: 500.0,
                tint: [1.2, 0.98, 0.75],
                noise: 0.01,
                wet_road: false,
                streaks: false,
                condition: tr.condition,
            },
            Condition::Night => Look {
                ambient: 0.035,
                diffuse: 0.0,
                sun: [0.0, 0.0, 1.0],
                sky_hor: [0.10, 0.07, 0.05],
                sky_top: [0.01, 0.01, 0.03],
                fog: [0.02, 0.02, 0.03],
                fog_dist: 120.0,
                tint: [1.0, 0.92, 0.75],
                noise: 0.045,
                wet_road: false,
                streaks: false,
                condition: tr.condition,
            },
            Condition::Rain => Look {
                ambient: 0.50,
                diffuse: 0.10,
                sun: [0.2, 0.3, 0.93],
                sky_hor: [0.55, 0.57, 0.62],
                sky_top: [0.35, 0.37, 0.42],
                fog: [0.50, 0.53, 0.58],
                fog_dist: 55.0,
                tint: [0.86, 0.93, 1.08],
                noise: 0.03,
                wet_road: true,
                streaks: true,
                condition: tr.condition,
            },
            Condition::Snow => Look {
                ambient: 0.95,
                diffuse: 0.12,
                sun: [0.2, 0.3, 0.93],
                sky_hor: [0.92, 0.92, 0.94],
                sky_top: [0.80, 0.82, 0.86],
                fog: [0.90, 0.90, 0.92],
                fog_dist: 80.0,
                tint: [0.95, 0.98, 1.06],
                noise: 0.02,
                wet_road: false,
                streaks: false,
                condition: tr.condition,
            },
        };
        look.tint = [look.tint[0] * jitter(4), look.tint[1] * jitter(5), look.tint[2] * jitter(6)];
        look
    }

    /// This look with `parts` taken from `other`.
    fn swap(mut self, other: &Look, parts: &[LookPart]) -> Self {
        for p in parts {
            match p {
                LookPart::Light => (self.ambient, self.diffuse, self.sun) = (other.ambient, other.diffuse, other.sun),
                LookPart::Sky => (self.sky_hor, self.sky_top) = (other.sky_hor, other.sky_top),
                LookPart::Fog => (self.fog, self.fog_dist) = (other.fog, other.fog_dist),
                LookPart::Road => self.wet_road = other.wet_road,
                LookPart::Tint => self.tint = other.tint,
                LookPart::Noise => self.noise = other.noise,
                LookPart::Streaks => self.streaks = other.streaks,
            }
        }
        self
    }
}

#[derive(Clone, Copy, Default)]
struct Hit {
    /// Perpendicular distance (no fish-eye), metres.
    d: f32,
    /// Distance along the ray, metres.
    t: f32,
    building: u32,
    /// Coordinate along the facade, metres.
    u: f32,
    /// Outward facade normal (x, y).
    n: [f32; 2],
}

/// Renders the view at `pose` into `out` (whose size must match `cam`).
pub fn render(town: &Town, tr: &Traversal, pose: &Pose, cam: &Camera, out: &mut RgbImage) {
    render_look(town, tr, pose, cam, &Look::new(tr), out);
}

/// Renders like [`render`], with the `parts` of the traversal's look taken from how the same
/// traversal would look under condition `from` (everything else, objects and all, unchanged):
/// for counterfactual views, e.g. a rain image with overcast's fog.
pub fn render_swapped(
    town: &Town,
    tr: &Traversal,
    pose: &Pose,
    cam: &Camera,
    from: Condition,
    parts: &[LookPart],
    out: &mut RgbImage,
) {
    let other = Look::new(&Traversal { condition: from, ..tr.clone() });
    render_look(town, tr, pose, cam, &Look::new(tr).swap(&other, parts), out);
}

fn render_look(town: &Town, tr: &Traversal, pose: &Pose, cam: &Camera, look: &Look, out: &mut RgbImage) {
    let (w, h) = (cam.width as usize, cam.height as usize);
    assert_eq!(out.pixels.len(), w * h * 3, "output buffer does not match the camera size");
    let f = (w as f32 / 2.0) / (cam.fov_deg.to_radians() / 2.0).tan();
    let hor = h as f32 * 0.47;
    let (px, py, yaw) = (pose.true_x, pose.true_y, pose.true_yaw);
    let mut nearest = vec![MAX_DIST; w];
    let mut col = vec![[0f32; 3]; h];
    let mut frame = vec![[0f32; 3]; w * h];
    for c in 0..w {
        let off = (w as f32 / 2.0 - c as f32 - 0.5) / f;
        let a = yaw + off.atan();
        let (dx, dy) = (a.cos(), a.sin());
        let cosr = 1.0 / (1.0 + off * off).sqrt();
        let hits = cast(town, px, py, dx, dy, cosr, hor, f, cam.height_m);
        if let Some(first) = hits.first() {
            nearest[c] = first.d;
        }
        // Sky and ground.
        for (y, px_out) in col.iter_mut().enumerate() {
            let yc = y as f32 + 0.5;
            *px_out = if yc < hor {
                sky(look, a, (hor - yc) / hor)
            } else {
                let d = f * cam.height_m / (yc - hor);
                let t = d / cosr;
                ground(town, look, px + t * dx, py + t * dy, t, off)
            };
        }
        // Buildings, far to near.
        for hit in hits.iter().rev() {
            let b = &town.buildings[hit.building as usize];
            let at = (px + hit.t * dx, py + hit.t * dy);
            let top = hor - f * (b.height - cam.height_m) / hit.d;
            let bot = hor + f * cam.height_m / hit.d;
            let (y0, y1) = (top.max(0.0) as usize, (bot.ceil().max(0.0) as usize).min(h));
            for (y, px_out) in col.iter_mut().enumerate().take(y1).skip(y0) {
                let v = cam.height_m + (hor - (y as f32 + 0.5)) * hit.d / f;
                *px_out = facade(town, tr, look, hit, b, v, off, at);
            }
        }
        for y in 0..h {
            frame[y * w + c] = col[y];
        }
    }
    occluders(tr, pose, look, &nearest, f, hor, cam, &mut frame);
    finish(tr, pose, look, f, hor, cam, &frame, out);
}

/// Marches a ray through the building map, returning up to [`MAX_HITS`] facades, nearest first,
/// each taller on screen than the ones before it (the only ones that can still be seen).
#[allow(clippy::too_many_arguments)]
fn cast(town: &Town, px: f32, py: f32, dx: f32, dy: f32, cosr: f32, hor: f32, f: f32, cam_h: f32) -> Vec<Hit> {
    let mut hits = Vec::with_capacity(MAX_HITS);
    let (mut mx, mut my) = ((px / CELL).floor() as i64, (py / CELL).floor() as i64);
    let step_x = if dx > 0.0 { 1 } else { -1 };
    let step_y = if dy > 0.0 { 1 } else { -1 };
    let ddx = if dx == 0.0 { f32::INFINITY } else { CELL / dx.abs() };
    let ddy = if dy == 0.0 { f32::INFINITY } else { CELL / dy.abs() };
    let mut sx = if dx > 0.0 { ((mx + 1) as f32 * CELL - px) / dx.abs() } else { (px - mx as f32 * CELL) / dx.abs() };
    let mut sy = if dy > 0.0 { ((my + 1) as f32 * CELL - py) / dy.abs() } else { (py - my as f32 * CELL) / dy.abs() };
    if dx == 0.0 {
        sx = f32::INFINITY;
    }
    if dy == 0.0 {
        sy = f32::INFINITY;
    }
    let n = town.cells as i64;
    let mut inside = 0u32;
    let mut best_top = f32::INFINITY;
    loop {
        let (t, side_x) = if sx < sy {
            let t = sx;
            sx += ddx;
            mx += step_x;
            (t, true)
        } else {
            let t = sy;
            sy += ddy;
            my += step_y;
            (t, false)
        };
        if t > MAX_DIST || mx < 0 || my < 0 || mx >= n || my >= n {
            break;
        }
        let b = town.map[(my * n + mx) as usize];
        if b != 0 && b != inside {
            let d = t * cosr;
            let top = hor - f * (town.buildings[b as usize].height - cam_h) / d;
            if top < best_top {
                let (u, nrm) = if side_x {
                    (py + t * dy, [-(step_x as f32), 0.0])
                } else {
                    (px + t * dx, [0.0, -(step_y as f32)])
                };
                hits.push(Hit { d, t, building: b, u, n: nrm });
                best_top = top;
                if hits.len() == MAX_HITS || top <= 0.0 {
                    break;
                }
            }
        }
        inside = b;
    }
    hits
}

/// True when the point (x, y, z) is in the shadow of a building, looking towards the sun.
fn in_shadow(town: &Town, look: &Look, x: f32, y: f32, z: f32) -> bool {
    let horiz = (look.sun[0] * look.sun[0] + look.sun[1] * look.sun[1]).sqrt().max(1e-3);
    let (sx, sy) = (look.sun[0] / horiz, look.sun[1] / horiz);
    let rise = look.sun[2] / horiz;
    const STEP: f32 = 2.5;
    for k in 1..=18 {
        let s = k as f32 * STEP;
        let b = town.building_at(x + sx * s, y + sy * s);
        if b != 0 && town.buildings[b as usize].height > z + s * rise {
            return true;
        }
    }
    false
}

/// Whether this look casts shadows (a clear sky).
fn shadows(look: &Look) -> bool {
    matches!(look.condition, Condition::Sun | Condition::Roadworks)
}

fn lerp3(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

fn scale(c: [f32; 3], s: f32) -> [f32; 3] {
    [c[0] * s, c[1] * s, c[2] * s]
}

fn sky(look: &Look, angle: f32, up: f32) -> [f32; 3] {
    let base = lerp3(look.sky_hor, look.sky_top, up.clamp(0.0, 1.0).sqrt());
    match look.condition {
        Condition::Night => base,
        _ => {
            // Clouds drift with direction: a soft band of noise across the sky.
            let cl = noise1(7, angle * 6.0 + up * 3.0) * noise1(11, angle * 2.0 - up * 5.0);
            let k = if look.condition == Condition::Sun { 0.35 } else { 0.12 };
            lerp3(base, [0.95, 0.95, 0.97], k * cl)
        }
    }
}

/// Night lighting at a point: headlights (forward cone) plus street lamps every 25 m along roads.
fn night_light(gx: f32, gy: f32, t: f32, off: f32) -> f32 {
    let lateral = t * off;
    let head = 2.2 * (-(lateral * lateral) / (2.0 * 3.0 * 3.0)).exp() / (1.0 + (t / 9.0) * (t / 9.0));
    let lx = (gx.rem_euclid(25.0) - 12.5).abs();
    let ly = (gy.rem_euclid(25.0) - 12.5).abs();
    let lamp = 0.55 * (-(lx * lx + ly * ly) / (2.0 * 5.0 * 5.0)).exp();
    head + lamp
}

fn ground(town: &Town, look: &Look, gx: f32, gy: f32, t: f32, off: f32) -> [f32; 3] {
    let rx = (gx.rem_euclid(BLOCK_PITCH) - BLOCK_PITCH / 2.0).abs(); // distance from block middle
    let ry = (gy.rem_euclid(BLOCK_PITCH) - BLOCK_PITCH / 2.0).abs();
    let dxr = BLOCK_PITCH / 2.0 - rx; // distance to the nearest north-south road centre line
    let dyr = BLOCK_PITCH / 2.0 - ry;
    let half = ROAD_WIDTH / 2.0;
    let mut albedo = if dxr < half || dyr < half {
        let tex = 0.9 + 0.2 * unit(hash3((gx * 2.0) as i64 as u64, (gy * 2.0) as i64 as u64, 5));
        let mut c = scale([0.33, 0.33, 0.35], tex);
        // Dashed centre lines and stop lines make the road itself informative.
        let on_ns = dxr < half && dyr >= half;
        let on_ew = dyr < half && dxr >= half;
        if (on_ns && dxr < 0.12 && gy.rem_euclid(6.0) < 3.0) || (on_ew && dyr < 0.12 && gx.rem_euclid(6.0) < 3.0) {
            c = [0.85, 0.85, 0.8];
        }
        if look.condition == Condition::Roadworks && unit(hash3((gx / 8.0) as u64, (gy / 8.0) as u64, 31)) < 0.2 {
            c = [0.45, 0.36, 0.28]; // dug-up patches
        }
        c
    } else if town.building_at(gx, gy) == 0 && (dxr > half + 4.0 && dyr > half + 4.0) {
        // Open lot: grass or gravel, chosen per lot.
        let lot = hash3((gx / 12.0) as u64, (gy / 12.0) as u64, 17);
        if unit(lot) < 0.6 {
            [0.25, 0.42, 0.2]
        } else {
            [0.5, 0.47, 0.42]
        }
    } else {
        [0.6, 0.6, 0.58] // sidewalk
    };
    if look.condition == Condition::Snow {
        // Snow everywhere but in two wheel tracks per lane.
        let lane = if dxr < half { dxr } else { dyr };
        let track = ((lane - 1.8).abs() < 0.4 || (lane - 4.0).abs() < 0.4) && lane < half;
        albedo = if track { lerp3(albedo, [0.9, 0.9, 0.92], 0.3) } else { [0.93, 0.93, 0.95] };
    }
    let light = match look.condition {
        Condition::Night => look.ambient + night_light(gx, gy, t, off),
        _ if shadows(look) && in_shadow(town, look, gx, gy, 0.0) => look.ambient,
        _ => look.ambient + look.diffuse * look.sun[2],
    };
    let mut c = scale(albedo, light);
    if look.wet_road {
        // Wet road: darker, with a sheen of the sky.
        c = lerp3(scale(c, 0.7), look.sky_hor, 0.15);
    }
    fog(look, c, t)
}

fn fog(look: &Look, c: [f32; 3], t: f32) -> [f32; 3] {
    lerp3(c, look.fog, 1.0 - (-t / look.fog_dist).exp())
}

#[allow(clippy::too_many_arguments)]
fn facade(
    town: &Town,
    tr: &Traversal,
    look: &Look,
    hit: &Hit,
    b: &Building,
    v: f32,
    off: f32,
    pos: (f32, f32),
) -> [f32; 3] {
    let u = hit.u;
    let night = look.condition == Condition::Night;
    let mut emissive = 0.0f32;
    let mut albedo;
    if v < 3.2 {
        // Ground floor: shop fronts with an awning.
        let seg = (u / 5.0).floor();
        let fu = u / 5.0 - seg;
        if v > 2.6 {
            albedo = b.shop;
        } else if v > 0.3 && fu > 0.1 && fu < 0.9 {
            albedo = scale(b.glass, 1.3);
            if night && unit(hash3(hit.building as u64, seg as i64 as u64, 3)) < 0.6 {
                emissive = 0.6;
            }
        } else {
            albedo = b.wall;
        }
    } else {
        let k = ((v - 3.2) / b.win_dy).floor();
        let fv = (v - 3.2) / b.win_dy - k;
        let j = (u / b.win_dx).floor();
        let fu = u / b.win_dx - j;
        let half = b.win_fill / 2.0;
        let grain = 0.92 + 0.16 * unit(hash3((u * 4.0) as i64 as u64, (v * 4.0) as i64 as u64, hit.building as u64));
        albedo = scale(b.wall, grain);
        if (fu - 0.5).abs() < half && fv > 0.25 && fv < 0.8 && v < b.height - 0.8 {
            albedo = b.glass;
            let wh = hash3(hit.building as u64, (k as i64 as u64) << 20 | (j as i64 as u64 & 0xFFFFF), tr.seed);
            if night && unit(wh) < 0.3 {
                emissive = 0.5 + 0.4 * unit(mix(wh));
            }
            if look.condition == Condition::Snow && fv < 0.32 {
                albedo = [0.95, 0.95, 0.97]; // snow on the sill
            }
        }
        match b.landmark {
            1 if ((u + v) / 1.5).floor() as i64 % 2 == 0 => albedo = b.accent,
            2 => {
                let cu = (u / 14.0).round() * 14.0;
                let r2 = (u - cu) * (u - cu) + (v - b.height * 0.55) * (v - b.height * 0.55);
                if r2 < 16.0 {
                    albedo = if (r2.sqrt() as i64) % 2 == 0 { b.accent } else { [0.95, 0.95, 0.9] };
                }
            }
            3 if b.height > 10.0 && v > b.height - 6.0 && v < b.height - 1.5 => {
                albedo = if ((v * 2.0) as i64 + (u / 3.0) as i64) % 3 == 0 { [0.1, 0.1, 0.1] } else { b.accent };
                if night {
                    emissive = 0.7;
                }
            }
            _ => {}
        }
        if v > b.height - 0.5 {
            albedo = scale(b.wall, 0.6); // cornice
            if look.condition == Condition::Snow {
                albedo = [0.95, 0.95, 0.97];
            }
        }
    }
    if look.condition == Condition::Roadworks {
        let works = unit(hash3(hit.building as u64, 77, 1));
        if works < 0.3 && v < 12.0 && (u.rem_euclid(2.5) < 0.25 || v.rem_euclid(2.0) < 0.25) {
            // Scaffolding of this roadworks period: a grid of poles and planks in front of the wall.
            albedo = [0.55, 0.5, 0.42];
        } else if works > 0.6 && v < 2.6 {
            // Hoardings along the pavement: plywood or painted panels with seams.
            albedo = if u.rem_euclid(1.25) < 0.06 {
                [0.2, 0.18, 0.15]
            } else if works > 0.8 {
                [0.2, 0.42, 0.25]
            } else {
                [0.62, 0.5, 0.33]
            };
        }
    }
    let light = match look.condition {
        Condition::Night => look.ambient + night_light(0.0, 0.0, hit.t, off) * 0.5,
        _ => {
            let ndot = (hit.n[0] * look.sun[0] + hit.n[1] * look.sun[1]).max(0.0);
            let (wx, wy) = (pos.0 + hit.n[0] * 0.6, pos.1 + hit.n[1] * 0.6);
            if ndot > 0.0 && shadows(look) && in_shadow(town, look, wx, wy, v) {
                look.ambient
            } else {
                look.ambient + look.diffuse * ndot
            }
        }
    };
    let mut c = scale(albedo, light);
    if emissive > 0.0 {
        c = [c[0] + emissive, c[1] + emissive * 0.85, c[2] + emissive * 0.55];
    }
    fog(look, c, hit.t)
}

/// Per-image occluders: cars ahead on the road, and at roadworks, barriers at works sites.
#[allow(clippy::too_many_arguments)]
fn occluders(
    tr: &Traversal,
    pose: &Pose,
    look: &Look,
    nearest: &[f32],
    f: f32,
    hor: f32,
    cam: &Camera,
    frame: &mut [[f32; 3]],
) {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let seed = hash3(pose.image_id, tr.seed, 0xCA7);
    let n_cars = (unit(seed) * 3.2) as u64;
    let mut boxes: Vec<(f32, f32, f32, f32, [f32; 3], u8)> = Vec::new(); // dist, lateral, width, height, colour, kind
    for k in 0..n_cars {
        let hk = hash3(seed, k, 1);
        let d = 6.0 + 30.0 * unit(hk);
        let lat = -5.0 + 10.0 * unit(mix(hk));
        let col = [unit(hash3(hk, 1, 2)), unit(hash3(hk, 2, 2)), unit(hash3(hk, 3, 2))];
        boxes.push((d, lat, 1.8, 1.5, col, 0));
    }
    if look.condition == Condition::Roadworks {
        // Works sites every ~40 m of route: rows of barriers on one or both sides.
        let site = hash3((pose.route_s / 40.0) as u64, 0x80AD, 3);
        if unit(site) < 0.7 {
            for k in 0..1 + (unit(hash3(site, 2, 2)) < 0.5) as u64 {
                let d = 6.0 + 14.0 * unit(hash3(site, k, 5));
                let side = if unit(hash3(site, k, 1)) < 0.5 { -1.0 } else { 1.0 };
                boxes.push((d, side * (2.5 + 2.0 * unit(hash3(site, k, 6))), 4.0, 1.2, [1.0, 0.45, 0.05], 1));
            }
        }
    }
    boxes.sort_by(|a, b| b.0.total_cmp(&a.0));
    for (d, lat, bw, bh, colr, kind) in boxes {
        let xc = w as f32 / 2.0 - f * lat / d;
        let half = f * bw / 2.0 / d;
        let y_bot = hor + f * cam.height_m / d;
        let y_top = hor - f * (bh - cam.height_m) / d;
        let (x0, x1) = ((xc - half).max(0.0) as usize, ((xc + half).max(0.0) as usize).min(w));
        let (y0, y1) = (y_top.max(0.0) as usize, (y_bot.max(0.0) as usize).min(h));
        for x in x0..x1 {
            if nearest[x] < d {
                continue;
            }
            for y in y0..y1 {
                let fy = (y as f32 - y_top) / (y_bot - y_top);
                let fx = (x as f32 - (xc - half)) / (2.0 * half);
                let mut c = match kind {
                    0 if fy < 0.4 && fx > 0.1 && fx < 0.9 => [0.08, 0.09, 0.12], // windows
                    0 if fy > 0.85 && !(0.25..=0.75).contains(&fx) => [0.03, 0.03, 0.03], // wheels
                    1 if ((fx * 8.0) as i64 + (fy * 3.0) as i64) % 2 == 0 => [0.95, 0.95, 0.95],
                    _ => colr,
                };
                let light = match look.condition {
                    Condition::Night => look.ambient + night_light(0.0, 0.0, d, lat / d) * 0.7,
                    _ => look.ambient + look.diffuse * 0.4,
                };
                c = scale(c, light);
                if look.condition == Condition::Night
                    && kind == 0
                    && fy > 0.55
                    && fy < 0.7
                    && !(0.15..=0.85).contains(&fx)
                {
                    c = [1.0, 0.15, 0.1]; // tail lights
                }
                frame[y * w + x] = fog(look, c, d);
            }
        }
    }
}

/// Colour cast, glare, rain streaks and sensor noise; then quantise to u8.
#[allow(clippy::too_many_arguments)]
fn finish(
    tr: &Traversal,
    pose: &Pose,
    look: &Look,
    f: f32,
    hor: f32,
    cam: &Camera,
    frame: &[[f32; 3]],
    out: &mut RgbImage,
) {
    let (w, h) = (cam.width as usize, cam.height as usize);
    // Sun glare: where the sun is in view, a wide bright bloom around it.
    let mut glare: Option<(f32, f32)> = None;
    if look.condition == Condition::Sun {
        let az = look.sun[1].atan2(look.sun[0]);
        let mut rel = az - pose.true_yaw;
        rel = (rel + PI).rem_euclid(2.0 * PI) - PI;
        if rel.abs() < 1.2 {
            let el = look.sun[2].asin();
            glare = Some((w as f32 / 2.0 - f * rel.tan(), hor - f * el.tan()));
        }
    }
    let seed = hash3(pose.image_id, tr.seed, 0x9015E);
    let mut streak = vec![false; if look.streaks { w * h } else { 0 }];
    if look.streaks {
        for k in 0..180u64 {
            let hk = hash3(seed, k, 4);
            let (x, y) = ((unit(hk) * w as f32) as i64, (unit(mix(hk)) * h as f32) as i64);
            for s in 0..8i64 {
                let (xx, yy) = (x + s / 3, y + s);
                if xx >= 0 && yy >= 0 && (xx as usize) < w && (yy as usize) < h {
                    streak[yy as usize * w + xx as usize] = true;
                }
            }
        }
    }
    let gain = tr.exposure;
    for (i, (c, o)) in frame.iter().zip(out.pixels.chunks_exact_mut(3)).enumerate() {
        let mut v = [c[0] * look.tint[0] * gain, c[1] * look.tint[1] * gain, c[2] * look.tint[2] * gain];
        if let Some((gx, gy)) = glare {
            let (x, y) = ((i % w) as f32, (i / w) as f32);
            let r2 = (x - gx) * (x - gx) + (y - gy) * (y - gy);
            let g = 1.2 * (-r2 / (2.0 * 60.0 * 60.0)).exp() + 0.2 * (-r2 / (2.0 * 160.0 * 160.0)).exp();
            v = [v[0] + g, v[1] + g * 0.95, v[2] + g * 0.8];
        }
        if !streak.is_empty() && streak[i] {
            v = lerp3(v, [0.8, 0.82, 0.86], 0.35);
        }
        let n = look.noise * approx_gauss(seed ^ i as u64);
        for k in 0..3 {
            o[k] = ((v[k] + n).clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
        }
    }
}
