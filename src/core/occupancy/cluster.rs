//! Clusters of occupied pixels.
//!
//! Two occupied pixels belong to the same cluster when a chain of occupied pixels joins them
//! with steps of L∞ length at most `1 + gap_px` (neighbours, "or nearly neighbouring" across a
//! gap of up to `gap_px` unoccupied pixels). Every occupied pixel is in exactly one cluster.
//! Clusters are found on horizontal runs of occupied pixels, so the cost is one pass over the
//! map plus work proportional to the number of runs.

// Index loops mirror the matrix and grid formulas they implement.
#![allow(clippy::needless_range_loop)]

/// Occupied pixels `x1..x2` of row `y`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Run {
    pub y: u32,
    pub x1: u32,
    pub x2: u32,
}

/// One cluster: its runs (in raster order) and bounding box (half-open pixel ranges).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Cluster {
    pub runs: Vec<Run>,
    pub x1: u32,
    pub y1: u32,
    pub x2: u32,
    pub y2: u32,
    pub pixels: usize,
}

/// Appends the runs of occupied pixels (p ≥ 0.5) of a row-major probability map to `out`.
/// Skips unoccupied stretches 64 pixels at a time (the OR of their bit patterns: below that
/// of 0.5, no pixel is ≥ 0.5; a negative or NaN value only sends the stretch to the finer
/// test), then sixteen at a time (a branch-free comparison), and runs through occupied
/// stretches sixteen at a time. All of these vectorise. NaN reads as unoccupied.
pub fn find_runs(probability: &[f32], width: usize, out: &mut Vec<Run>) {
    const CHUNK: usize = 16;
    const WIDE: usize = 64;
    // The bits of every f32 from 0.5 up (to +∞) are at least these, as unsigned integers,
    // so an OR of bit patterns below them has no such value.
    const HALF_BITS: u32 = 0x3F00_0000;
    debug_assert_eq!(0.5f32.to_bits(), HALF_BITS);
    // NaN is unoccupied (and does not stop the scan).
    let occupied = |p: f32| p >= 0.5;
    out.clear();
    for (y, row) in probability.chunks_exact(width).enumerate() {
        let mut x = 0;
        while x < width {
            if !occupied(row[x]) {
                while x + WIDE <= width
                    && row[x..x + WIDE]
                        .iter()
                        .fold(0u32, |acc, &p| acc | p.to_bits())
                        < HALF_BITS
                {
                    x += WIDE;
                }
                while x + CHUNK <= width
                    && !row[x..x + CHUNK]
                        .iter()
                        .fold(false, |acc, &p| acc | (p >= 0.5))
                {
                    x += CHUNK;
                }
                while x < width && !occupied(row[x]) {
                    x += 1;
                }
                if x == width {
                    break;
                }
            }
            let start = x;
            while x + CHUNK <= width
                && row[x..x + CHUNK]
                    .iter()
                    .fold(true, |acc, &p| acc & (p >= 0.5))
            {
                x += CHUNK;
            }
            while x < width && occupied(row[x]) {
                x += 1;
            }
            out.push(Run {
                y: y as u32,
                x1: start as u32,
                x2: x as u32,
            });
        }
    }
}

fn find(parent: &mut [usize], mut i: usize) -> usize {
    while parent[i] != i {
        parent[i] = parent[parent[i]];
        i = parent[i];
    }
    i
}

fn union(parent: &mut [usize], a: usize, b: usize) {
    let (ra, rb) = (find(parent, a), find(parent, b));
    if ra != rb {
        // The smaller index stays root, so cluster order follows raster order.
        let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
        parent[hi] = lo;
    }
}

/// Groups raster-ordered runs into clusters (ordered by their first pixel in raster order).
pub fn cluster_runs(runs: &[Run], gap_px: u32) -> Vec<Cluster> {
    let mut parent: Vec<usize> = (0..runs.len()).collect();
    // Index of the first run of each row seen so far, to look back `gap_px + 1` rows.
    let mut row_starts: Vec<(u32, usize)> = Vec::new();
    for i in 0..runs.len() {
        let run = runs[i];
        if row_starts.last().is_none_or(|&(y, _)| y != run.y) {
            row_starts.push((run.y, i));
        }
        // Same row: the previous run, across a gap of at most gap_px.
        if i > 0 && runs[i - 1].y == run.y && run.x1 - runs[i - 1].x2 <= gap_px {
            union(&mut parent, i, i - 1);
        }
        // Earlier rows within reach.
        let current_row = row_starts.len() - 1;
        for &(y, start) in row_starts[..current_row].iter().rev() {
            if run.y - y > gap_px + 1 {
                break;
            }
            let mut j = start;
            while j < runs.len() && runs[j].y == y {
                let other = runs[j];
                if other.x1 <= run.x2 + gap_px && run.x1 <= other.x2 + gap_px {
                    union(&mut parent, i, j);
                }
                j += 1;
            }
        }
    }
    let mut index_of_root: Vec<usize> = vec![usize::MAX; runs.len()];
    let mut clusters: Vec<Cluster> = Vec::new();
    for i in 0..runs.len() {
        let root = find(&mut parent, i);
        let run = runs[i];
        if index_of_root[root] == usize::MAX {
            index_of_root[root] = clusters.len();
            clusters.push(Cluster {
                runs: Vec::new(),
                x1: run.x1,
                y1: run.y,
                x2: run.x2,
                y2: run.y + 1,
                pixels: 0,
            });
        }
        let c = &mut clusters[index_of_root[root]];
        c.runs.push(run);
        c.x1 = c.x1.min(run.x1);
        c.x2 = c.x2.max(run.x2);
        c.y2 = c.y2.max(run.y + 1);
        c.pixels += (run.x2 - run.x1) as usize;
    }
    clusters
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::Rng;

    /// Reference: flood fill over occupied pixels with steps of L∞ length ≤ 1 + gap.
    fn flood_labels(
        occupied: &[bool],
        width: usize,
        height: usize,
        gap: i64,
    ) -> Vec<Option<usize>> {
        let mut label = vec![None; occupied.len()];
        let mut next = 0;
        for start in 0..occupied.len() {
            if !occupied[start] || label[start].is_some() {
                continue;
            }
            let mut stack = vec![start];
            label[start] = Some(next);
            while let Some(i) = stack.pop() {
                let (x, y) = ((i % width) as i64, (i / width) as i64);
                for dy in -(gap + 1)..=(gap + 1) {
                    for dx in -(gap + 1)..=(gap + 1) {
                        let (nx, ny) = (x + dx, y + dy);
                        if nx < 0 || ny < 0 || nx >= width as i64 || ny >= height as i64 {
                            continue;
                        }
                        let j = ny as usize * width + nx as usize;
                        if occupied[j] && label[j].is_none() {
                            label[j] = Some(next);
                            stack.push(j);
                        }
                    }
                }
            }
            next += 1;
        }
        label
    }

    #[test]
    fn clusters_match_a_flood_fill_and_cover_every_occupied_pixel_once() {
        let mut rng = Rng::seed_from_u64(9);
        for gap in [0u32, 1, 2, 4] {
            for density in [0.02, 0.1, 0.3] {
                let (w, h) = (40 + rng.below(30) as usize, 20 + rng.below(30) as usize);
                let occupied: Vec<bool> = (0..w * h).map(|_| rng.chance(density)).collect();
                let codes: Vec<f32> = occupied
                    .iter()
                    .map(|&o| if o { 1.0 } else { 0.0 })
                    .collect();
                let mut runs = Vec::new();
                find_runs(&codes, w, &mut runs);
                let clusters = cluster_runs(&runs, gap);
                let mut owner: Vec<Option<usize>> = vec![None; w * h];
                for (k, c) in clusters.iter().enumerate() {
                    let mut count = 0;
                    for r in &c.runs {
                        for x in r.x1..r.x2 {
                            let i = r.y as usize * w + x as usize;
                            assert!(owner[i].is_none(), "pixel in two clusters");
                            owner[i] = Some(k);
                            count += 1;
                            assert!(x >= c.x1 && x < c.x2 && r.y >= c.y1 && r.y < c.y2);
                        }
                    }
                    assert_eq!(count, c.pixels);
                }
                let reference = flood_labels(&occupied, w, h, i64::from(gap));
                for i in 0..w * h {
                    assert_eq!(owner[i].is_some(), occupied[i]);
                }
                // Same partition: labels correspond one to one.
                let mut map = std::collections::HashMap::new();
                for i in 0..w * h {
                    if let (Some(a), Some(b)) = (owner[i], reference[i]) {
                        assert_eq!(*map.entry(a).or_insert(b), b, "gap {gap} density {density}");
                    }
                }
                assert_eq!(map.len(), clusters.len());
                assert_eq!(
                    clusters.len(),
                    reference.iter().flatten().max().map_or(0, |m| m + 1)
                );
            }
        }
    }

    #[test]
    fn runs_match_a_pixel_by_pixel_scan() {
        let mut rng = Rng::seed_from_u64(17);
        let odd = [
            0.5,
            0.499_999_97,
            -0.0,
            1.0,
            f32::NAN,
            -1.0,
            0.0,
            f32::INFINITY,
        ];
        for (width, density) in [(1, 0.5), (63, 0.01), (64, 0.0), (200, 0.002), (333, 0.3)] {
            let height = 7;
            let p: Vec<f32> = (0..width * height)
                .map(|_| {
                    if rng.chance(0.01) {
                        odd[rng.below(odd.len() as u64) as usize]
                    } else if rng.chance(density) {
                        rng.uniform_in(0.5, 1.0) as f32
                    } else {
                        rng.uniform_in(0.0, 0.5) as f32
                    }
                })
                .collect();
            let mut expected = Vec::new();
            for y in 0..height {
                let mut x = 0;
                while x < width {
                    if p[y * width + x] >= 0.5 {
                        let start = x;
                        while x < width && p[y * width + x] >= 0.5 {
                            x += 1;
                        }
                        expected.push(Run {
                            y: y as u32,
                            x1: start as u32,
                            x2: x as u32,
                        });
                    } else {
                        x += 1;
                    }
                }
            }
            let mut runs = vec![Run { y: 9, x1: 9, x2: 9 }];
            find_runs(&p, width, &mut runs);
            assert_eq!(runs, expected, "width {width}");
        }
    }

    #[test]
    fn a_gap_of_two_joins_across_two_empty_pixels_only() {
        // Row: X . . X . . . X
        let codes: Vec<f32> = [1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0].to_vec();
        let mut runs = Vec::new();
        find_runs(&codes, 8, &mut runs);
        let clusters = cluster_runs(&runs, 2);
        assert_eq!(clusters.len(), 2);
        assert_eq!(
            (clusters[0].x1, clusters[0].x2, clusters[0].pixels),
            (0, 4, 2)
        );
        assert_eq!(cluster_runs(&runs, 3).len(), 1);
    }
}
