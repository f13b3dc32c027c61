//! Place-separated splits: every importer's images are divided by where they were taken, not
//! only by traversal. A test region (by default the quarter of the route furthest along its
//! main direction) holds the reference traversal's map, the query traversals' queries and the
//! other traversals' held-out test images; a buffer around it (25 m by default: the paper's
//! negative radius) goes to `val`; outside both, images train. So no train image lies within
//! the buffer of an image the evaluation uses.
//!
//! An importer gives each image its traversal's role first (split `reference`, `query`, or
//! `train` for any other traversal); [`separate`] turns roles into splits by place.

use std::collections::BTreeMap;

use quarry_store::Split;

use crate::pipeline::ImportItem;

/// Where the test region lies.
#[derive(Clone, Debug, PartialEq)]
pub enum TestRegion {
    /// The half-plane across the reference traversal's main direction holding this share of
    /// its images, at the end furthest east (or north, for a route running north-south).
    Share(f64),
    /// An easting/northing box: (min easting, min northing, max easting, max northing).
    Box([f64; 4]),
    /// The data set's own splits (its folders say train, val, test): only the buffer is drawn,
    /// train images near an evaluated one go to `val`.
    Given,
    /// No test region: splits by traversal only. Evaluation then reports places the network
    /// was trained on; only for a user who asks for it.
    None,
}

/// The default test region: a quarter of the route.
pub const DEFAULT_TEST_REGION: TestRegion = TestRegion::Share(0.25);

/// The default buffer between train and test region, metres (the paper's negative radius).
pub const DEFAULT_BUFFER_M: f64 = 25.0;

impl std::str::FromStr for TestRegion {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let s = s.trim();
        let usage = "use share:F (0 < F < 1, the share of the route's reference images; default share:0.25), \
                     box:E0,N0,E1,N1 (metres), or none";
        if s == "none" {
            return Ok(TestRegion::None);
        }
        if let Some(f) = s.strip_prefix("share:") {
            let f: f64 = f.parse().map_err(|_| format!("--test-region {s:?}: {f:?} is not a number; {usage}"))?;
            if !(f > 0.0 && f < 1.0) {
                return Err(format!("--test-region {s:?}: the share must lie strictly between 0 and 1; {usage}"));
            }
            return Ok(TestRegion::Share(f));
        }
        if let Some(b) = s.strip_prefix("box:") {
            let v: Vec<f64> = b
                .split(',')
                .map(|x| x.trim().parse::<f64>())
                .collect::<Result<_, _>>()
                .map_err(|_| format!("--test-region {s:?}: the box needs four numbers E0,N0,E1,N1; {usage}"))?;
            let ok = v.len() == 4 && v.iter().all(|x| x.is_finite()) && v[0] < v[2] && v[1] < v[3];
            if !ok {
                return Err(format!("--test-region {s:?}: the box needs E0 < E1 and N0 < N1, four finite numbers"));
            }
            return Ok(TestRegion::Box([v[0], v[1], v[2], v[3]]));
        }
        Err(format!("--test-region {s:?}: {usage}"))
    }
}

impl std::fmt::Display for TestRegion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TestRegion::Share(s) => write!(f, "share:{s}"),
            TestRegion::Box(b) => write!(f, "box:{},{},{},{}", b[0], b[1], b[2], b[3]),
            TestRegion::Given => write!(f, "as the data set's folders give it"),
            TestRegion::None => write!(f, "none"),
        }
    }
}

/// How [`separate`] divides an import.
#[derive(Clone, Debug)]
pub struct RegionOptions {
    /// The test region.
    pub region: TestRegion,
    /// Images outside the test region closer than this to one inside it go to `val`, metres.
    pub buffer_m: f64,
    /// The split of query-traversal images outside the test region and its buffer: `val` (held
    /// out, the validation queries `quarry eval --split val` uses) or `train`.
    pub queries_outside: Split,
}

/// What [`separate`] did, for the import report.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct RegionReport {
    /// The test region as given (`share:0.25`, `box:...`, `none`).
    pub region: String,
    /// Its bounds: (min easting, min northing, max easting, max northing) of its images.
    pub bounds: Option<[f64; 4]>,
    /// Buffer width, metres.
    pub buffer_m: f64,
    /// Images per split.
    pub counts: BTreeMap<String, u64>,
    /// Images moved to `val` because they lie in the buffer.
    pub buffered: u64,
    /// The smallest distance from a train image to a test, query or reference image, metres
    /// (None: one of the two sets is empty).
    pub separation_m: Option<f64>,
}

impl std::fmt::Display for RegionReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "test region {}", self.region)?;
        if let Some(b) = self.bounds {
            write!(f, " (easting {:.1}..{:.1}, northing {:.1}..{:.1})", b[0], b[2], b[1], b[3])?;
        }
        write!(f, ", buffer {} m ({} images to val)", self.buffer_m, self.buffered)?;
        let counts: Vec<String> = self.counts.iter().map(|(s, n)| format!("{s} {n}")).collect();
        write!(f, "; splits: {}", counts.join(", "))?;
        match self.separation_m {
            Some(d) => write!(f, "; nearest train image to a test/query/reference image: {d:.1} m"),
            None => write!(f, "; no train image, or nothing to evaluate"),
        }
    }
}

/// Positions of items.
fn positions<'a>(items: impl Iterator<Item = &'a ImportItem>) -> Vec<[f64; 2]> {
    items.map(|it| [it.meta.easting, it.meta.northing]).collect()
}

/// Whether each item lies in the test region.
fn in_region(items: &[ImportItem], region: &TestRegion) -> Result<Vec<bool>, String> {
    match region {
        TestRegion::None => Ok(vec![false; items.len()]),
        TestRegion::Given => Ok(items.iter().map(|it| quarry_geo::held_out(it.meta.split as u8)).collect()),
        TestRegion::Box(b) => Ok(items
            .iter()
            .map(|it| (b[0]..=b[2]).contains(&it.meta.easting) && (b[1]..=b[3]).contains(&it.meta.northing))
            .collect()),
        TestRegion::Share(share) => {
            let refs = positions(items.iter().filter(|it| it.meta.split == Split::Reference));
            if refs.len() < 2 {
                return Err(format!(
                    "--test-region share:{share} needs a reference traversal of at least 2 images ({} here); \
                     name one, or give the region as box:E0,N0,E1,N1",
                    refs.len()
                ));
            }
            // The route's main direction: the principal axis of the reference positions.
            let n = refs.len() as f64;
            let mean = [refs.iter().map(|p| p[0]).sum::<f64>() / n, refs.iter().map(|p| p[1]).sum::<f64>() / n];
            let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
            for p in &refs {
                let (dx, dy) = (p[0] - mean[0], p[1] - mean[1]);
                (sxx, syy, sxy) = (sxx + dx * dx, syy + dy * dy, sxy + dx * dy);
            }
            let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
            let mut axis = [angle.cos(), angle.sin()];
            // Towards the east, or the north for a route running north-south.
            if (axis[0].abs() >= axis[1].abs() && axis[0] < 0.0) || (axis[0].abs() < axis[1].abs() && axis[1] < 0.0) {
                axis = [-axis[0], -axis[1]];
            }
            let along = |p: [f64; 2]| (p[0] - mean[0]) * axis[0] + (p[1] - mean[1]) * axis[1];
            let mut s: Vec<f64> = refs.iter().map(|&p| along(p)).collect();
            s.sort_by(f64::total_cmp);
            let keep = ((share * n).round() as usize).clamp(1, refs.len() - 1);
            let cut = s[refs.len() - keep];
            Ok(items.iter().map(|it| along([it.meta.easting, it.meta.northing]) >= cut).collect())
        }
    }
}

/// Turns the traversal roles of `items` (split `reference`, `query`, or `train` for any other
/// traversal) into place-separated splits: in the test region reference → `reference`, query
/// → `query`, other → `test`; outside it within `buffer_m` of a test-region image → `val`;
/// beyond, query → `opts.queries_outside`, the rest → `train`. With [`TestRegion::Given`] the
/// splits stay but train images within the buffer of a test, query or reference image go to
/// `val`; with [`TestRegion::None`] the roles stay the splits. Fails (naming what to change) when the region holds no reference
/// image or no query image, or leaves nothing to train on.
pub fn separate(items: &mut [ImportItem], opts: &RegionOptions) -> Result<RegionReport, String> {
    let mut report = RegionReport { region: opts.region.to_string(), buffer_m: opts.buffer_m, ..Default::default() };
    if opts.region != TestRegion::None {
        if !(opts.buffer_m.is_finite() && opts.buffer_m >= 0.0) {
            return Err(format!("--buffer-m {}: use a distance of 0 metres or more", opts.buffer_m));
        }
        let inside = in_region(items, &opts.region)?;
        let role_in = |split: Split| items.iter().zip(&inside).filter(|(it, &i)| i && it.meta.split == split).count();
        if opts.region != TestRegion::Given && (role_in(Split::Reference) == 0 || role_in(Split::Query) == 0) {
            return Err(format!(
                "the test region {} holds {} reference and {} query images: it needs both (move or widen it)",
                opts.region,
                role_in(Split::Reference),
                role_in(Split::Query)
            ));
        }
        let test_pos = positions(items.iter().zip(&inside).filter(|(_, &i)| i).map(|(it, _)| it));
        let given = opts.region == TestRegion::Given;
        // With the data set's splits only its train images can move (its val stays val).
        let outside: Vec<usize> =
            (0..items.len()).filter(|&k| !inside[k] && (!given || items[k].meta.split == Split::Train)).collect();
        let dist = quarry_geo::nearest_distances(&positions(outside.iter().map(|&k| &items[k])), &test_pos);
        let mut bounds = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
        for p in &test_pos {
            bounds = [bounds[0].min(p[0]), bounds[1].min(p[1]), bounds[2].max(p[0]), bounds[3].max(p[1])];
        }
        report.bounds = (!test_pos.is_empty()).then_some(bounds);
        for (it, _) in items.iter_mut().zip(&inside).filter(|(it, &i)| i && it.meta.split == Split::Train) {
            it.meta.split = Split::Test;
        }
        for (&k, &d) in outside.iter().zip(&dist) {
            let meta = &mut items[k].meta;
            meta.split = if d < opts.buffer_m {
                report.buffered += 1;
                Split::Val
            } else if meta.split == Split::Query {
                opts.queries_outside
            } else {
                Split::Train
            };
        }
        if !given && !items.iter().any(|it| it.meta.split == Split::Train) {
            return Err(format!(
                "the test region {} and its {} m buffer leave no image to train on: make it smaller",
                opts.region, opts.buffer_m
            ));
        }
    }
    for it in items.iter() {
        *report.counts.entry(it.meta.split.name().to_string()).or_insert(0) += 1;
    }
    let train = positions(items.iter().filter(|it| it.meta.split == Split::Train));
    let held = positions(items.iter().filter(|it| quarry_geo::held_out(it.meta.split as u8)));
    if !train.is_empty() && !held.is_empty() {
        report.separation_m = quarry_geo::nearest_distances(&train, &held).into_iter().reduce(f64::min);
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use quarry_store::ImageMeta;

    fn item(e: f64, n: f64, split: Split) -> ImportItem {
        ImportItem {
            path: "x".into(),
            meta: ImageMeta {
                easting: e,
                northing: n,
                yaw: 0.0,
                timestamp_us: 0,
                sequence: 0,
                condition: 0,
                split,
                width: 0,
                height: 0,
            },
        }
    }

    fn opts(region: TestRegion) -> RegionOptions {
        RegionOptions { region, buffer_m: 25.0, queries_outside: Split::Val }
    }

    #[test]
    fn regions_parse_and_print() {
        assert_eq!("share:0.3".parse::<TestRegion>(), Ok(TestRegion::Share(0.3)));
        assert_eq!("box:0,1,2,3".parse::<TestRegion>(), Ok(TestRegion::Box([0.0, 1.0, 2.0, 3.0])));
        assert_eq!("none".parse::<TestRegion>(), Ok(TestRegion::None));
        for bad in ["share:1", "share:x", "box:0,1,2", "box:2,0,1,3", "quarter"] {
            assert!(bad.parse::<TestRegion>().is_err(), "{bad}");
        }
        assert_eq!(TestRegion::Share(0.25).to_string(), "share:0.25");
    }

    #[test]
    fn a_route_running_west_is_cut_at_its_east_end_with_a_buffer() {
        // A straight route along easting 0..1000 m: reference, a query traversal and a train one.
        let mut items = Vec::new();
        for k in 0..=100 {
            let e = 1000.0 - 10.0 * k as f64;
            items.push(item(e, 0.0, Split::Reference));
            items.push(item(e + 3.0, 1.0, Split::Query));
            items.push(item(e - 2.0, -1.0, Split::Train));
        }
        let r = separate(&mut items, &opts(DEFAULT_TEST_REGION)).unwrap();
        let test_min = items.iter().filter(|it| it.meta.split == Split::Reference).map(|it| it.meta.easting);
        assert!(test_min.fold(f64::INFINITY, f64::min) >= 740.0, "the east quarter");
        assert!(r.separation_m.unwrap() >= 25.0 && r.buffered > 0, "{r}");
        assert_eq!(r.counts["reference"], 25, "a quarter of the 101 reference images");
        assert!(r.counts["train"] > 0 && r.counts["query"] > 0 && r.counts["test"] > 0 && r.counts["val"] > 0);
        assert!(r.to_string().contains("buffer 25 m"), "{r}");
    }

    #[test]
    fn a_region_without_queries_or_train_images_is_refused() {
        let mut items: Vec<ImportItem> = (0..10).map(|k| item(k as f64 * 10.0, 0.0, Split::Reference)).collect();
        items.push(item(0.0, 0.0, Split::Query));
        let e = separate(&mut items.clone(), &opts(DEFAULT_TEST_REGION)).unwrap_err();
        assert!(e.contains("0 query images"), "{e}");
        let e = separate(&mut items, &opts(TestRegion::Box([-1.0, -1.0, 100.0, 1.0]))).unwrap_err();
        assert!(e.contains("no image to train on"), "{e}");
    }

    proptest! {
        #[test]
        fn no_train_image_lies_within_the_buffer_of_an_evaluated_one(
            pts in proptest::collection::vec((0.0f64..500.0, 0.0f64..80.0, 0u8..3), 30..200),
            share in 0.1f64..0.6,
            buffer in 0.0f64..40.0,
        ) {
            let mut items: Vec<ImportItem> = pts
                .iter()
                .map(|&(e, n, r)| item(e, n, [Split::Reference, Split::Query, Split::Train][r as usize]))
                .collect();
            let o = RegionOptions { region: TestRegion::Share(share), buffer_m: buffer, queries_outside: Split::Train };
            if let Ok(r) = separate(&mut items, &o) {
                let train = positions(items.iter().filter(|it| it.meta.split == Split::Train));
                let held = positions(items.iter().filter(|it| quarry_geo::held_out(it.meta.split as u8)));
                for p in &train {
                    for q in &held {
                        prop_assert!(((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt() >= buffer);
                    }
                }
                prop_assert!(r.separation_m.is_none_or(|d| d >= buffer));
            }
        }
    }
}
