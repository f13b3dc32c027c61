//! Stateless hashing: every texture, window and occluder is a pure function of ids and the seed,
//! so any image can be rendered alone, in any order, on any thread, with the same bytes.

/// SplitMix64 finaliser: a fast, well-mixed 64-bit hash step.
pub fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hash of three values.
pub fn hash3(a: u64, b: u64, c: u64) -> u64 {
    mix(mix(mix(a) ^ b) ^ c)
}

/// Maps a hash to [0, 1).
pub fn unit(h: u64) -> f32 {
    (h >> 40) as f32 / (1u64 << 24) as f32
}

/// Smooth 1-D value noise in [0, 1) with unit feature size.
pub fn noise1(seed: u64, x: f32) -> f32 {
    let i = x.floor();
    let f = x - i;
    let a = unit(hash3(seed, i as i64 as u64, 0));
    let b = unit(hash3(seed, (i as i64 + 1) as u64, 0));
    let t = f * f * (3.0 - 2.0 * f);
    a + (b - a) * t
}

/// A standard normal sample from two hashes (Box–Muller).
pub fn gauss(h: u64) -> f32 {
    let u1 = unit(mix(h)).max(1e-7);
    let u2 = unit(mix(h ^ 0xABCD));
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// A cheap near-normal sample (unit variance) from one hash: the sum of three 21-bit uniforms.
/// Used for per-pixel sensor noise, where [`gauss`]'s logarithm and cosine would dominate.
pub fn approx_gauss(h: u64) -> f32 {
    let m = mix(h);
    let u = |s: u32| ((m >> s) & 0x1F_FFFF) as f32 / 2_097_152.0;
    (u(0) + u(21) + u(42) - 1.5) * 2.0
}
