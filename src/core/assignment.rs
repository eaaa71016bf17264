//! Rectangular linear assignment (minimum-cost bipartite matching).
//!
//! The solver is the shortest-augmenting-path method of Jonker–Volgenant as described by
//! D. F. Crouse, "On implementing 2D rectangular assignment algorithms", IEEE TAES 52(4), 2016:
//! one Dijkstra-like search per row over reduced costs, then a dual update and an augmentation.
//! It is exact (an optimal assignment of `min(rows, cols)` pairs) and `O(n³)`.
//!
//! Among several optimal assignments the choice is fixed by three rules, chosen to coincide with
//! SciPy's `linear_sum_assignment`, on which the reference scorers (TrackEval, py-motmetrics) are
//! built, so that ties resolve the same way in both: rows are processed in order; the columns
//! still to scan are kept in a list that starts in reverse order and is compacted by moving its
//! last entry into the slot just taken; among columns of equal path cost a free one wins,
//! otherwise the first found. Tall matrices are solved transposed.
//!
//! The solver owns its scratch buffers, so a tracker can keep one and reuse it every frame.

use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum AssignmentError {
    #[error("cost matrix has {len} entries, expected {rows} × {cols}")]
    Shape {
        rows: usize,
        cols: usize,
        len: usize,
    },
    #[error("cost matrix entry ({row}, {col}) is {value}: costs must be finite or +inf")]
    InvalidCost { row: usize, col: usize, value: f64 },
    #[error("no complete assignment exists (too many forbidden pairs)")]
    Infeasible,
}

/// Reusable solver; see the module documentation.
#[derive(Debug, Default)]
pub struct AssignmentSolver {
    cost: Vec<f64>,
    u: Vec<f64>,
    v: Vec<f64>,
    shortest_path_costs: Vec<f64>,
    path: Vec<usize>,
    col4row: Vec<usize>,
    row4col: Vec<usize>,
    visited_rows: Vec<bool>,
    visited_cols: Vec<bool>,
    remaining: Vec<usize>,
}

const NONE: usize = usize::MAX;

impl AssignmentSolver {
    pub fn new() -> Self {
        Self::default()
    }

    /// Minimises the total cost of `min(rows, cols)` (row, column) pairs of the row-major
    /// `rows × cols` matrix `cost`, writing the pairs into `out` sorted by row.
    pub fn solve(
        &mut self,
        rows: usize,
        cols: usize,
        cost: &[f64],
        out: &mut Vec<(usize, usize)>,
    ) -> Result<(), AssignmentError> {
        out.clear();
        if cost.len() != rows * cols {
            return Err(AssignmentError::Shape {
                rows,
                cols,
                len: cost.len(),
            });
        }
        for (k, &value) in cost.iter().enumerate() {
            if value.is_nan() || value == f64::NEG_INFINITY {
                return Err(AssignmentError::InvalidCost {
                    row: k / cols.max(1),
                    col: k % cols.max(1),
                    value,
                });
            }
        }
        if rows == 0 || cols == 0 {
            return Ok(());
        }
        let transpose = cols < rows;
        let (nr, nc) = if transpose {
            (cols, rows)
        } else {
            (rows, cols)
        };
        self.cost.clear();
        if transpose {
            self.cost.resize(nr * nc, 0.0);
            for i in 0..rows {
                for j in 0..cols {
                    self.cost[j * rows + i] = cost[i * cols + j];
                }
            }
        } else {
            self.cost.extend_from_slice(cost);
        }
        self.run(nr, nc)?;
        if transpose {
            // col4row maps each (transposed) row = original column to its original row.
            out.extend(
                self.col4row[..nr]
                    .iter()
                    .enumerate()
                    .map(|(orig_col, &orig_row)| (orig_row, orig_col)),
            );
            out.sort_unstable();
        } else {
            out.extend(self.col4row[..nr].iter().enumerate().map(|(r, &c)| (r, c)));
        }
        Ok(())
    }

    fn run(&mut self, nr: usize, nc: usize) -> Result<(), AssignmentError> {
        reset(&mut self.u, nr, 0.0);
        reset(&mut self.v, nc, 0.0);
        reset(&mut self.shortest_path_costs, nc, f64::INFINITY);
        reset(&mut self.path, nc, NONE);
        reset(&mut self.col4row, nr, NONE);
        reset(&mut self.row4col, nc, NONE);
        reset(&mut self.visited_rows, nr, false);
        reset(&mut self.visited_cols, nc, false);
        reset(&mut self.remaining, nc, 0);

        for current_row in 0..nr {
            let (sink, min_value) = self.augmenting_path(nc, current_row)?;

            self.u[current_row] += min_value;
            for i in 0..nr {
                if self.visited_rows[i] && i != current_row {
                    self.u[i] += min_value - self.shortest_path_costs[self.col4row[i]];
                }
            }
            for j in 0..nc {
                if self.visited_cols[j] {
                    self.v[j] -= min_value - self.shortest_path_costs[j];
                }
            }

            let mut j = sink;
            loop {
                let i = self.path[j];
                self.row4col[j] = i;
                std::mem::swap(&mut self.col4row[i], &mut j);
                if i == current_row {
                    break;
                }
            }
        }
        Ok(())
    }

    /// Shortest augmenting path from `start_row` to a free column; returns the sink column and
    /// the path's reduced cost.
    fn augmenting_path(
        &mut self,
        nc: usize,
        start_row: usize,
    ) -> Result<(usize, f64), AssignmentError> {
        let mut min_value = 0.0;
        let mut num_remaining = nc;
        for (it, slot) in self.remaining.iter_mut().enumerate() {
            *slot = nc - it - 1;
        }
        self.visited_rows.fill(false);
        self.visited_cols.fill(false);
        self.shortest_path_costs.fill(f64::INFINITY);

        let mut i = start_row;
        loop {
            let mut index = NONE;
            let mut lowest = f64::INFINITY;
            self.visited_rows[i] = true;
            let cost_row = &self.cost[i * nc..(i + 1) * nc];
            for it in 0..num_remaining {
                let j = self.remaining[it];
                let reduced = min_value + cost_row[j] - self.u[i] - self.v[j];
                if reduced < self.shortest_path_costs[j] {
                    self.path[j] = i;
                    self.shortest_path_costs[j] = reduced;
                }
                let spc = self.shortest_path_costs[j];
                if spc < lowest || (spc == lowest && self.row4col[j] == NONE) {
                    lowest = spc;
                    index = it;
                }
            }
            min_value = lowest;
            if min_value == f64::INFINITY || index == NONE {
                return Err(AssignmentError::Infeasible);
            }
            let j = self.remaining[index];
            self.visited_cols[j] = true;
            num_remaining -= 1;
            self.remaining[index] = self.remaining[num_remaining];
            if self.row4col[j] == NONE {
                return Ok((j, min_value));
            }
            i = self.row4col[j];
        }
    }
}

fn reset<T: Copy>(buffer: &mut Vec<T>, len: usize, value: T) {
    buffer.clear();
    buffer.resize(len, value);
}

/// One-shot convenience: the optimal pairs of `cost` (rows × cols, row-major), sorted by row.
pub fn solve_min(
    rows: usize,
    cols: usize,
    cost: &[f64],
) -> Result<Vec<(usize, usize)>, AssignmentError> {
    let mut out = Vec::new();
    AssignmentSolver::new().solve(rows, cols, cost, &mut out)?;
    Ok(out)
}

/// A scored (row, column) pair for [`greedy_matching`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScoredPair {
    pub score: f64,
    pub row: usize,
    pub col: usize,
}

/// Greedy one-to-one matching, best score first, ties by row then column. Sorts `pairs` into
/// that order (a total order for distinct pairs, so the sort, which does not allocate, gives
/// the same order as a stable one), then takes each pair whose row and column are both still
/// free: afterwards `row_match[r]` is the column row `r` took (`rows` entries) and
/// `col_taken[c]` whether column `c` was taken (`cols` entries). The buffers are reused.
pub fn greedy_matching(
    pairs: &mut [ScoredPair],
    rows: usize,
    cols: usize,
    row_match: &mut Vec<Option<usize>>,
    col_taken: &mut Vec<bool>,
) {
    pairs.sort_unstable_by(|a, b| {
        b.score
            .total_cmp(&a.score)
            .then(a.row.cmp(&b.row))
            .then(a.col.cmp(&b.col))
    });
    row_match.clear();
    row_match.resize(rows, None);
    col_taken.clear();
    col_taken.resize(cols, false);
    for p in pairs.iter() {
        if row_match[p.row].is_none() && !col_taken[p.col] {
            row_match[p.row] = Some(p.col);
            col_taken[p.col] = true;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Minimum over all injective maps from the smaller side to the larger one.
    fn brute_force_min(rows: usize, cols: usize, cost: &[f64]) -> f64 {
        fn go(
            r: usize,
            rows: usize,
            cols: usize,
            cost: &[f64],
            used: &mut Vec<bool>,
            acc: f64,
            best: &mut f64,
        ) {
            if r == rows {
                *best = best.min(acc);
                return;
            }
            for c in 0..cols {
                if !used[c] {
                    used[c] = true;
                    go(
                        r + 1,
                        rows,
                        cols,
                        cost,
                        used,
                        acc + cost[r * cols + c],
                        best,
                    );
                    used[c] = false;
                }
            }
        }
        let (r, c, m) = if rows <= cols {
            (rows, cols, cost.to_vec())
        } else {
            let mut t = vec![0.0; rows * cols];
            for i in 0..rows {
                for j in 0..cols {
                    t[j * rows + i] = cost[i * cols + j];
                }
            }
            (cols, rows, t)
        };
        let mut best = f64::INFINITY;
        go(0, r, c, &m, &mut vec![false; c], 0.0, &mut best);
        best
    }

    fn total(cols: usize, cost: &[f64], pairs: &[(usize, usize)]) -> f64 {
        pairs.iter().map(|&(r, c)| cost[r * cols + c]).sum()
    }

    #[test]
    fn picks_the_cheaper_diagonal() {
        let cost = [4.0, 1.0, 3.0, 2.0, 0.0, 5.0, 3.0, 2.0, 2.0];
        let pairs = solve_min(3, 3, &cost).unwrap();
        assert_eq!(pairs, vec![(0, 1), (1, 0), (2, 2)]);
        assert_eq!(total(3, &cost, &pairs), 5.0);
    }

    #[test]
    fn constant_matrix_gives_the_identity() {
        let pairs = solve_min(3, 4, &[1.0; 12]).unwrap();
        assert_eq!(pairs, vec![(0, 0), (1, 1), (2, 2)]);
    }

    #[test]
    fn tall_matrices_are_sorted_by_row() {
        // 3 rows, 2 columns: row 1 is left out.
        let cost = [1.0, 9.0, 9.0, 9.0, 9.0, 1.0];
        assert_eq!(solve_min(3, 2, &cost).unwrap(), vec![(0, 0), (2, 1)]);
    }

    #[test]
    fn empty_sides_give_no_pairs() {
        assert!(solve_min(0, 3, &[]).unwrap().is_empty());
        assert!(solve_min(2, 0, &[]).unwrap().is_empty());
    }

    #[test]
    fn nan_and_wrong_shapes_are_errors() {
        assert!(matches!(
            solve_min(1, 2, &[0.0, f64::NAN]),
            Err(AssignmentError::InvalidCost { row: 0, col: 1, .. })
        ));
        assert!(matches!(
            solve_min(2, 2, &[0.0; 3]),
            Err(AssignmentError::Shape { .. })
        ));
    }

    #[test]
    fn forbidden_pairs_can_make_it_infeasible() {
        let inf = f64::INFINITY;
        assert_eq!(
            solve_min(2, 2, &[1.0, inf, 2.0, inf]),
            Err(AssignmentError::Infeasible)
        );
    }

    proptest! {
        #[test]
        fn optimal_like_brute_force(rows in 1usize..6, cols in 1usize..6,
                                    seed in proptest::collection::vec(0u8..20, 36)) {
            // Small integer costs make ties common, which is where solvers go wrong.
            let cost: Vec<f64> = (0..rows * cols).map(|k| f64::from(seed[k]) - 5.0).collect();
            let pairs = solve_min(rows, cols, &cost).unwrap();
            prop_assert_eq!(pairs.len(), rows.min(cols));
            let mut seen_r = vec![false; rows];
            let mut seen_c = vec![false; cols];
            for &(r, c) in &pairs {
                prop_assert!(!seen_r[r] && !seen_c[c]);
                seen_r[r] = true;
                seen_c[c] = true;
            }
            prop_assert!(pairs.windows(2).all(|w| w[0].0 < w[1].0));
            let got = total(cols, &cost, &pairs);
            let best = brute_force_min(rows, cols, &cost);
            prop_assert!((got - best).abs() < 1e-9, "got {} best {}", got, best);
        }

        #[test]
        fn reused_solver_equals_fresh_solver(a in proptest::collection::vec(-10.0f64..10.0, 12),
                                              b in proptest::collection::vec(-10.0f64..10.0, 20)) {
            let mut solver = AssignmentSolver::new();
            let mut out = Vec::new();
            solver.solve(3, 4, &a, &mut out).unwrap();
            solver.solve(5, 4, &b, &mut out).unwrap();
            prop_assert_eq!(out, solve_min(5, 4, &b).unwrap());
        }
    }

    #[test]
    fn greedy_matching_takes_the_best_free_pair_first_ties_by_row_then_column() {
        let pair = |score, row, col| ScoredPair { score, row, col };
        let mut pairs = vec![
            pair(0.5, 0, 0),
            pair(0.9, 1, 0),
            pair(0.7, 0, 1),
            pair(0.7, 2, 1),
            pair(0.6, 2, 2),
        ];
        let (mut rows, mut cols) = (Vec::new(), Vec::new());
        greedy_matching(&mut pairs, 4, 3, &mut rows, &mut cols);
        assert_eq!(rows, [Some(1), Some(0), Some(2), None]);
        assert_eq!(cols, [true, true, true]);
        assert_eq!(pairs[0], pair(0.9, 1, 0));
        assert_eq!(pairs[1], pair(0.7, 0, 1));
    }
}
