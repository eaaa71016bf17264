//! Occupancy tracker speed: `cargo bench --bench occupancy`.
//!
//! A 1242 × 375 map (KITTI's image size) with ten moving objects, tracked with 500 particles
//! per track (forty maps in turn, 75 MB: each comes from memory, not the cache; and the same
//! with the map just read), against two plain passes over the same map for scale: summing the
//! probabilities, and computing the 8-bit uncertainty map. And the same size of map from the
//! second generator (`tracker synth crossing`: crossing elliptical blobs that merge and split,
//! weak objects, one-frame uncertainty dropouts, clutter, pixel noise), ten objects.

use divan::{black_box, Bencher};
use tracker::core::occupancy::map::OccupancyMap;
use tracker::core::occupancy::tracker::{OccupancyConfig, OccupancyTracker};
use tracker::core::rng::Rng;
use tracker::synth::crossing::{CrossingConfig, CrossingScene, Phenomena};

fn main() {
    divan::main();
}

const WIDTH: usize = 1242;
const HEIGHT: usize = 375;
const OBJECTS: usize = 10;

/// Frame `k` of ten boxes moving right at different speeds and rows, soft background noise.
fn frame(k: usize, rng: &mut Rng) -> OccupancyMap {
    let mut p: Vec<f32> = (0..WIDTH * HEIGHT)
        .map(|_| rng.uniform_in(0.02, 0.1) as f32)
        .collect();
    for i in 0..OBJECTS {
        let (w, h) = (40 + 7 * i, 30 + 5 * i);
        let x0 = (20 + 110 * i + 2 * k * (1 + i % 3)) % (WIDTH - w);
        let y0 = 10 + (i % 4) * 85;
        for y in y0..(y0 + h).min(HEIGHT) {
            for x in x0..x0 + w {
                p[y * WIDTH + x] = rng.uniform_in(0.85, 0.98) as f32;
            }
        }
    }
    OccupancyMap::new(WIDTH, HEIGHT, p).unwrap()
}

fn frames(n: usize) -> Vec<OccupancyMap> {
    let mut rng = Rng::seed_from_u64(7);
    (0..n).map(|k| frame(k, &mut rng)).collect()
}

/// A tracker that has seen the first ten maps, so that all ten tracks exist and are
/// confirmed before timing, and its generator.
fn warmed_up(maps: &[OccupancyMap], particles: usize) -> (OccupancyTracker, Rng) {
    let (tracker, rng) = after_warm_up(maps, particles);
    let live = tracker.existence().len();
    assert!(live >= OBJECTS, "{live} tracks after warm-up");
    (tracker, rng)
}

/// A tracker with `particles` per track that has seen the first [`WARM_UP`] maps, and its
/// generator.
fn after_warm_up(maps: &[OccupancyMap], particles: usize) -> (OccupancyTracker, Rng) {
    let config = OccupancyConfig {
        particles,
        ..OccupancyConfig::default()
    };
    let mut tracker = OccupancyTracker::new(config).unwrap();
    let mut rng = Rng::seed_from_u64(1);
    for map in &maps[..WARM_UP] {
        tracker.step(map, 0.1, &mut rng);
    }
    (tracker, rng)
}

const WARM_UP: usize = 10;

/// The plain pass for scale: the sum of the probabilities.
fn sum(map: &OccupancyMap) -> f64 {
    map.probabilities().iter().map(|&p| f64::from(p)).sum()
}

#[divan::bench(args = [500])]
fn track_1242x375_ten_objects(bencher: Bencher, particles: usize) {
    let maps = frames(40);
    let (mut tracker, mut rng) = warmed_up(&maps, particles);
    let mut k = WARM_UP;
    bencher
        .counter(divan::counter::ItemsCount::new(1usize))
        .bench_local(|| {
            let out = tracker.step(black_box(&maps[k % maps.len()]), 0.1, &mut rng);
            k += 1;
            out.tracks.len()
        });
}

#[divan::bench]
fn plain_pass_sum(bencher: Bencher) {
    let map = &frames(1)[0];
    bencher
        .counter(divan::counter::ItemsCount::new(1usize))
        .bench(|| sum(black_box(map)));
}

#[divan::bench]
fn plain_pass_uncertainty_map(bencher: Bencher) {
    let map = &frames(1)[0];
    bencher
        .counter(divan::counter::ItemsCount::new(1usize))
        .bench(|| black_box(map).uncertainty_u8());
}

/// The same, with each map read once just before the step (as after decoding it or receiving
/// it): the first one reads every map from memory, as a map that arrives while the cache
/// holds other work would be.
#[divan::bench(args = [500])]
fn track_1242x375_ten_objects_map_in_cache(bencher: Bencher, particles: usize) {
    let maps = frames(40);
    let (mut tracker, mut rng) = warmed_up(&maps, particles);
    let mut k = WARM_UP;
    bencher
        .with_inputs(|| {
            let map = &maps[k % maps.len()];
            k += 1;
            black_box(sum(map));
            map
        })
        .bench_local_values(|map| tracker.step(black_box(map), 0.1, &mut rng).tracks.len());
}

/// Frames 30–69 of a `synth crossing` sequence with ten objects (most of them in view by
/// then), as maps.
fn crossing_frames() -> Vec<OccupancyMap> {
    let config = CrossingConfig {
        width: WIDTH,
        height: HEIGHT,
        frames: 120,
        objects: OBJECTS,
        phenomena: Phenomena::ALL,
    };
    CrossingScene::new(config, 3)
        .skip(30 - WARM_UP)
        .take(40 + WARM_UP)
        .map(|f| {
            let p = f
                .probability
                .iter()
                .map(|&v| f32::from(v) / 65535.0)
                .collect();
            OccupancyMap::new(WIDTH, HEIGHT, p).unwrap()
        })
        .collect()
}

#[divan::bench(args = [500])]
fn track_1242x375_crossing_scene(bencher: Bencher, particles: usize) {
    let maps = crossing_frames();
    let (mut tracker, mut rng) = after_warm_up(&maps, particles);
    // Only the maps after the warm-up, in turn: the scene does not jump back in time.
    let timed = &maps[WARM_UP..];
    let mut k = 0;
    bencher
        .counter(divan::counter::ItemsCount::new(1usize))
        .bench_local(|| {
            let out = tracker.step(black_box(&timed[k % timed.len()]), 0.1, &mut rng);
            k += 1;
            out.tracks.len()
        });
}
