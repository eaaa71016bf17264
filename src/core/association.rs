//! The association sum of the multi-object likelihood (particle mode's expensive part).
//!
//! With Poisson clutter of intensity κ, detection probability p_D and single-object likelihood
//! g, the likelihood of a detection set Z given objects X is
//!
//! `φ(Z|X) = e^(−∫κ) · Π_z κ(z) · Π_i (1 − p_D(x_i)) · Σ_θ Π_{(i,j) ∈ θ} r_ij`,
//! `r_ij = p_D(x_i) g(z_j|x_i) / ((1 − p_D(x_i)) κ(z_j))`,
//!
//! where θ runs over every one-to-one partial matching of objects to detections (the empty one
//! included). This module computes `log Σ_θ Π r_ij` from the matrix of `log r_ij`, with
//! `-inf` for pairs outside the gate:
//!
//! 1. **Clusters**: objects and detections joined by a gated pair form connected components;
//!    the sum factorises over them (a pair never crosses components), so it is computed per
//!    component and the logs added.
//! 2. **Exact** inside a component whose smaller side has at most [`EXACT_LIMIT`] members: a
//!    dynamic programme over the subsets of the smaller side, O(larger · 2^smaller), in log space.
//! 3. **Approximate** beyond: the best matching's term (found by the assignment solver) plus
//!    every matching that differs from it by dropping one of its pairs. This is a lower bound of
//!    the exact sum, and the result says it is approximate.
//!
//! Pure; the solver owns its scratch buffers so a tracker can reuse one per frame.

use super::assignment::AssignmentSolver;

/// Largest component (smaller side) summed exactly: 2^12 subsets.
pub const EXACT_LIMIT: usize = 12;

/// `log Σ_θ Π r_ij`, and whether every component was summed exactly.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AssociationSum {
    pub log_sum: f64,
    pub exact: bool,
}

/// `ln(e^a + e^b)` without overflow (`-inf` is the log of 0).
pub(crate) fn log_add(a: f64, b: f64) -> f64 {
    if a == f64::NEG_INFINITY {
        return b;
    }
    if b == f64::NEG_INFINITY {
        return a;
    }
    let hi = a.max(b);
    hi + ((a - hi).exp() + (b - hi).exp()).ln()
}

/// Reusable buffers for [`AssociationSolver::log_sum`].
#[derive(Debug, Default)]
pub struct AssociationSolver {
    parent: Vec<usize>,
    dp: Vec<f64>,
    next: Vec<f64>,
    assignment: AssignmentSolver,
    pairs: Vec<(usize, usize)>,
    cost: Vec<f64>,
}

impl AssociationSolver {
    pub fn new() -> Self {
        Self::default()
    }

    fn find(&mut self, mut i: usize) -> usize {
        while self.parent[i] != i {
            self.parent[i] = self.parent[self.parent[i]];
            i = self.parent[i];
        }
        i
    }

    /// `log Σ_θ Π r_ij` for the row-major `objects × detections` matrix `log_r` (`-inf` =
    /// gated out; NaN is treated as gated out).
    pub fn log_sum(&mut self, objects: usize, detections: usize, log_r: &[f64]) -> AssociationSum {
        debug_assert_eq!(log_r.len(), objects * detections);
        let gated = |v: f64| v.is_nan() || v == f64::NEG_INFINITY;
        // Union-find over objects (0..objects) and detections (objects..objects+detections).
        self.parent.clear();
        self.parent.extend(0..objects + detections);
        for i in 0..objects {
            for j in 0..detections {
                if !gated(log_r[i * detections + j]) {
                    let (a, b) = (self.find(i), self.find(objects + j));
                    if a != b {
                        self.parent[a.max(b)] = a.min(b);
                    }
                }
            }
        }
        let mut total = AssociationSum {
            log_sum: 0.0,
            exact: true,
        };
        let mut members_objects: Vec<Vec<usize>> = Vec::new();
        let mut members_detections: Vec<Vec<usize>> = Vec::new();
        let mut component_of_root: Vec<usize> = vec![usize::MAX; objects + detections];
        for node in 0..objects + detections {
            let root = self.find(node);
            if component_of_root[root] == usize::MAX {
                component_of_root[root] = members_objects.len();
                members_objects.push(Vec::new());
                members_detections.push(Vec::new());
            }
            let c = component_of_root[root];
            if node < objects {
                members_objects[c].push(node);
            } else {
                members_detections[c].push(node - objects);
            }
        }
        for (rows, cols) in members_objects.iter().zip(&members_detections) {
            if rows.is_empty() || cols.is_empty() {
                continue; // only the empty matching: a factor of 1
            }
            let part = self.component(rows, cols, detections, log_r, EXACT_LIMIT);
            total.log_sum += part.log_sum;
            total.exact &= part.exact;
        }
        total
    }

    fn component(
        &mut self,
        rows: &[usize],
        cols: &[usize],
        stride: usize,
        log_r: &[f64],
        exact_limit: usize,
    ) -> AssociationSum {
        let value = |r: usize, c: usize| {
            let v = log_r[rows[r] * stride + cols[c]];
            if v.is_nan() {
                f64::NEG_INFINITY
            } else {
                v
            }
        };
        // Subsets of the smaller side; the larger side is walked one member at a time.
        let transposed = cols.len() > rows.len();
        let (small, large) = if transposed {
            (rows.len(), cols.len())
        } else {
            (cols.len(), rows.len())
        };
        let at = |l: usize, s: usize| if transposed { value(s, l) } else { value(l, s) };
        if small <= exact_limit {
            let size = 1usize << small;
            self.dp.clear();
            self.dp.resize(size, f64::NEG_INFINITY);
            self.dp[0] = 0.0;
            for l in 0..large {
                self.next.clear();
                self.next.extend_from_slice(&self.dp);
                for mask in 0..size {
                    let base = self.dp[mask];
                    if base == f64::NEG_INFINITY {
                        continue;
                    }
                    for s in 0..small {
                        if mask & (1 << s) == 0 {
                            let v = at(l, s);
                            if v != f64::NEG_INFINITY {
                                let m = mask | (1 << s);
                                self.next[m] = log_add(self.next[m], base + v);
                            }
                        }
                    }
                }
                std::mem::swap(&mut self.dp, &mut self.next);
            }
            let log_sum = self.dp.iter().copied().fold(f64::NEG_INFINITY, log_add);
            return AssociationSum {
                log_sum,
                exact: true,
            };
        }
        // Too large: the best matching and its one-pair-fewer neighbours.
        let (n_rows, n_cols) = (rows.len(), cols.len());
        // Gated pairs get a finite cost far above any real one; the solver needs finite costs.
        let finite_max = (0..n_rows)
            .flat_map(|r| (0..n_cols).map(move |c| (r, c)))
            .map(|(r, c)| value(r, c))
            .filter(|v| v.is_finite())
            .fold(0.0f64, |a, v| a.max(v.abs()));
        let forbidden = 1e3 * (1.0 + finite_max) * (n_rows + n_cols) as f64;
        self.cost.clear();
        for r in 0..n_rows {
            for c in 0..n_cols {
                // Maximise Σ max(log r, 0): a pair with r < 1 lowers the term, so it is better
                // left out of the best matching.
                let v = value(r, c);
                self.cost.push(if v.is_finite() {
                    -(v.max(0.0))
                } else {
                    forbidden
                });
            }
        }
        self.assignment
            .solve(n_rows, n_cols, &self.cost, &mut self.pairs)
            .expect("association costs are finite");
        let chosen: Vec<f64> = self
            .pairs
            .iter()
            .map(|&(r, c)| value(r, c))
            .filter(|v| v.is_finite() && *v > 0.0)
            .collect();
        let best: f64 = chosen.iter().sum();
        let mut log_sum = best;
        for v in &chosen {
            log_sum = log_add(log_sum, best - v);
        }
        AssociationSum {
            log_sum,
            exact: false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::Rng;

    /// Every partial injective map from objects to detections, enumerated.
    fn brute_force(objects: usize, detections: usize, log_r: &[f64]) -> f64 {
        fn go(
            i: usize,
            objects: usize,
            detections: usize,
            log_r: &[f64],
            used: &mut Vec<bool>,
            acc: f64,
            out: &mut f64,
        ) {
            if i == objects {
                *out = log_add(*out, acc);
                return;
            }
            go(i + 1, objects, detections, log_r, used, acc, out); // object i missed
            for j in 0..detections {
                let v = log_r[i * detections + j];
                if !used[j] && v != f64::NEG_INFINITY {
                    used[j] = true;
                    go(i + 1, objects, detections, log_r, used, acc + v, out);
                    used[j] = false;
                }
            }
        }
        let mut out = f64::NEG_INFINITY;
        go(
            0,
            objects,
            detections,
            log_r,
            &mut vec![false; detections],
            0.0,
            &mut out,
        );
        out
    }

    fn random_matrix(rng: &mut Rng, objects: usize, detections: usize, gate: f64) -> Vec<f64> {
        (0..objects * detections)
            .map(|_| {
                if rng.chance(gate) {
                    rng.uniform_in(-8.0, 12.0)
                } else {
                    f64::NEG_INFINITY
                }
            })
            .collect()
    }

    #[test]
    fn exact_sum_equals_brute_force_enumeration() {
        let mut rng = Rng::seed_from_u64(4);
        let mut solver = AssociationSolver::new();
        for _ in 0..400 {
            let (n, m) = (rng.below(6) as usize, rng.below(6) as usize);
            let gate = [0.2, 0.5, 1.0][rng.below(3) as usize];
            let log_r = random_matrix(&mut rng, n, m, gate);
            let got = solver.log_sum(n, m, &log_r);
            let want = brute_force(n, m, &log_r);
            assert!(got.exact);
            assert!(
                (got.log_sum - want).abs() <= 1e-9 * (1.0 + want.abs()),
                "{n}×{m}: {} vs {want}",
                got.log_sum
            );
        }
    }

    #[test]
    fn nothing_gated_in_leaves_only_the_empty_matching() {
        let mut solver = AssociationSolver::new();
        let s = solver.log_sum(3, 2, &[f64::NEG_INFINITY; 6]);
        assert_eq!(
            s,
            AssociationSum {
                log_sum: 0.0,
                exact: true
            }
        );
        assert_eq!(solver.log_sum(0, 4, &[]).log_sum, 0.0);
        // One pair: 1 + r.
        let s = solver.log_sum(1, 1, &[2.0f64.ln()]);
        assert!((s.log_sum - 3.0f64.ln()).abs() < 1e-12);
        // Two objects competing for one detection: 1 + r1 + r2.
        let s = solver.log_sum(2, 1, &[2.0f64.ln(), 5.0f64.ln()]);
        assert!((s.log_sum - 8.0f64.ln()).abs() < 1e-12);
    }

    #[test]
    fn independent_clusters_multiply() {
        let mut rng = Rng::seed_from_u64(5);
        let mut solver = AssociationSolver::new();
        let a = random_matrix(&mut rng, 3, 2, 1.0);
        let b = random_matrix(&mut rng, 2, 3, 1.0);
        // Block-diagonal 5 × 5 from a (rows 0-2, cols 0-1) and b (rows 3-4, cols 2-4).
        let mut joint = vec![f64::NEG_INFINITY; 25];
        for r in 0..3 {
            for c in 0..2 {
                joint[r * 5 + c] = a[r * 2 + c];
            }
        }
        for r in 0..2 {
            for c in 0..3 {
                joint[(r + 3) * 5 + c + 2] = b[r * 3 + c];
            }
        }
        let sum = solver.log_sum(3, 2, &a).log_sum + solver.log_sum(2, 3, &b).log_sum;
        let s = solver.log_sum(5, 5, &joint);
        assert!((s.log_sum - sum).abs() < 1e-9 && s.exact);
    }

    #[test]
    fn large_clusters_are_approximated_from_below_and_flagged() {
        let mut rng = Rng::seed_from_u64(6);
        let mut solver = AssociationSolver::new();
        let n = EXACT_LIMIT + 2;
        // A dominant diagonal: the best matching carries most of the mass.
        let dominant = |rng: &mut Rng, n: usize| -> Vec<f64> {
            (0..n * n)
                .map(|k| {
                    if k / n == k % n {
                        10.0 + rng.uniform()
                    } else {
                        rng.uniform_in(-6.0, -2.0)
                    }
                })
                .collect()
        };
        let log_r = dominant(&mut rng, n);
        let approx = solver.log_sum(n, n, &log_r);
        assert!(!approx.exact);
        let best: f64 = (0..n).map(|i| log_r[i * n + i]).sum();
        assert!(approx.log_sum >= best - 1e-9);
        // On matrices small enough for both paths: the approximation is a lower bound and,
        // when one matching dominates, close.
        for _ in 0..20 {
            let m = 2 + rng.below(6) as usize;
            let small = dominant(&mut rng, m);
            let all: Vec<usize> = (0..m).collect();
            let exact = solver.component(&all, &all, m, &small, EXACT_LIMIT);
            let forced = solver.component(&all, &all, m, &small, 0);
            assert!(exact.exact && !forced.exact);
            assert!(
                forced.log_sum <= exact.log_sum + 1e-9,
                "{} > {}",
                forced.log_sum,
                exact.log_sum
            );
            assert!(
                exact.log_sum - forced.log_sum < 1e-3,
                "{} vs {}",
                forced.log_sum,
                exact.log_sum
            );
        }
    }
}
