//! Gated object–detection pairs, their clusters, and per-particle association sums with a
//! sample of the association.
//!
//! A [`PairTable`] is built once per frame for every prior bin and detection pass: the log
//! single-object likelihood of every gated pair and the connected components of the pair graph.
//! A particle holds a subset of the bin's objects (the survivors) and a subset of the pass's
//! detections (its set Z_i); its association sum factorises over the table's clusters, because a
//! particle's own clusters only split the table's. Each cluster's restricted sum is exact (a
//! dynamic programme over the subsets of its smaller side) up to [`EXACT_LIMIT`] members on that
//! side; beyond, the sum is the lower bound of [`crate::core::association`] and the sample is the
//! best assignment (counted in [`ClusterSolver::approximate`]).
//!
//! Ratios are handled in linear space with `log r` clamped to [−700, [`MAX_LOG_RATIO`]] (a
//! ratio of e^50 is decisive anyway), and a step of the dynamic programme whose values grow
//! large is scaled down by a power of two (exact), so a long chain of strong pairs cannot
//! overflow.
//!
//! Beyond the exact limit the best assignment factorises over the components of the pairs worth
//! more than leaving both members unmatched (`r > 1`), and each component is solved on its own.

use std::cell::RefCell;
use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

use crate::core::assignment::AssignmentSolver;

/// Most "open" members a step of the frontier programme may carry (2^8 states): larger
/// clusters are approximated. Dense scenes (30 overlapping objects) otherwise spend
/// milliseconds per particle on sums whose extra terms barely move the weights.
pub const EXACT_LIMIT: usize = 8;

/// Largest `log r` used; larger values are clamped (see the module docs).
pub const MAX_LOG_RATIO: f64 = 50.0;

/// `ln 10⁶`: a pair this much less likely than the best pair of its object and than the best
/// pair of its detection is dropped from the table (see [`PairTable::rebuild`]).
pub const RELATIVE_PRUNE: f64 = 13.815_510_557_964_274;

/// No detection: the object was missed (or, for a detection, it is clutter or a birth).
pub const NONE: u32 = u32::MAX;

/// Cost of a pair the best-assignment fallback must not use (finite, so the solver stays feasible).
const FORBIDDEN: f64 = 1e18;

/// Bit set over objects or detections of one frame (at most [`MAX_MEMBERS`]).
pub type Mask = u128;

/// Most objects of one bin, and most detections of one pass, a frame can hold.
pub const MAX_MEMBERS: usize = 128;

#[derive(Clone, Debug, Default)]
struct Cluster {
    objects: Vec<u32>,
    detections: Vec<u32>,
    object_mask: Mask,
    detection_mask: Mask,
}

/// The gated pairs of one prior bin and one detection pass.
#[derive(Clone, Debug, Default)]
pub struct PairTable {
    objects: usize,
    detections: usize,
    /// Row-major `objects × detections`: the pair's `log g` term, `-inf` outside the gate.
    log_pair: Vec<f64>,
    /// Per offset given to [`PairTable::rebuild`]: `r = exp(log_pair + offset)` (clamped, 0
    /// outside the gate), row-major.
    ratios: Vec<Vec<f64>>,
    clusters: Vec<Cluster>,
    /// Problems already solved this frame: (cluster, offset index, alive, included) → index
    /// into `pool`. Particles whose survivors and detection sets agree on a cluster (all of
    /// them with threshold sets, many with stochastic sets in small clusters) share the solved
    /// tables and only draw their own sample.
    memo: RefCell<Memo>,
    /// Solved problems; the first `pool_used` belong to this frame, the rest keep their buffers.
    pool: RefCell<(Vec<Solved>, usize)>,
}

/// (cluster, offset index, alive, included) → index of the solved problem.
type Memo = HashMap<(u32, u32, Mask, Mask), u32, BuildHasherDefault<MixHasher>>;

/// A small multiply–mix hasher for the memo's fixed-width keys (SipHash's DoS resistance is
/// not needed for keys made by the tracker itself). Lookups only: iteration order is unused.
#[derive(Default)]
struct MixHasher(u64);

impl MixHasher {
    #[inline]
    fn mix(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
}

impl Hasher for MixHasher {
    #[inline]
    fn finish(&self) -> u64 {
        let h = self.0;
        (h ^ (h >> 29)).wrapping_mul(0xbf58_476d_1ce4_e5b9) ^ (h >> 32)
    }
    fn write(&mut self, bytes: &[u8]) {
        for chunk in bytes.chunks(8) {
            let mut b = [0u8; 8];
            b[..chunk.len()].copy_from_slice(chunk);
            self.mix(u64::from_le_bytes(b));
        }
    }
    #[inline]
    fn write_u32(&mut self, v: u32) {
        self.mix(v as u64);
    }
    #[inline]
    fn write_u64(&mut self, v: u64) {
        self.mix(v);
    }
    #[inline]
    fn write_u128(&mut self, v: u128) {
        self.mix(v as u64);
        self.mix((v >> 64) as u64);
    }
}

impl PairTable {
    /// Rebuilds the table from `fill(i, j)`, the pair's `log g` (`-inf` = gated out), and
    /// precomputes the ratios for each of `offsets` (`log r = log g + offset`).
    pub fn rebuild(
        &mut self,
        objects: usize,
        detections: usize,
        offsets: &[f64],
        fill: impl FnMut(usize, usize) -> f64,
    ) {
        assert!(objects <= MAX_MEMBERS && detections <= MAX_MEMBERS);
        self.objects = objects;
        self.detections = detections;
        self.log_pair.clear();
        self.memo.get_mut().clear();
        self.pool.get_mut().1 = 0;
        let mut fill = fill;
        for i in 0..objects {
            for j in 0..detections {
                self.log_pair.push(fill(i, j));
            }
        }
        // A pair far weaker than the best pair of its object and the best pair of its detection
        // carries no weight in any sum that matters: gate it out so clusters stay small.
        let mut row_best = vec![f64::NEG_INFINITY; objects];
        let mut col_best = vec![f64::NEG_INFINITY; detections];
        for (k, &v) in self.log_pair.iter().enumerate() {
            let (i, j) = (k / detections, k % detections);
            row_best[i] = row_best[i].max(v);
            col_best[j] = col_best[j].max(v);
        }
        for (k, v) in self.log_pair.iter_mut().enumerate() {
            let (i, j) = (k / detections, k % detections);
            if *v < row_best[i] - RELATIVE_PRUNE && *v < col_best[j] - RELATIVE_PRUNE {
                *v = f64::NEG_INFINITY;
            }
        }
        self.ratios.resize_with(offsets.len(), Vec::new);
        for (ratios, &offset) in self.ratios.iter_mut().zip(offsets) {
            ratios.clear();
            ratios.extend(self.log_pair.iter().map(|&v| {
                if v > f64::NEG_INFINITY {
                    (v + offset).clamp(-700.0, MAX_LOG_RATIO).exp()
                } else {
                    0.0
                }
            }));
        }
        // Union-find over objects then detections.
        let mut parent: Vec<usize> = (0..objects + detections).collect();
        fn find(parent: &mut [usize], mut i: usize) -> usize {
            while parent[i] != i {
                parent[i] = parent[parent[i]];
                i = parent[i];
            }
            i
        }
        for i in 0..objects {
            for j in 0..detections {
                if self.log_pair[i * detections + j] > f64::NEG_INFINITY {
                    let (a, b) = (find(&mut parent, i), find(&mut parent, objects + j));
                    if a != b {
                        parent[a.max(b)] = a.min(b);
                    }
                }
            }
        }
        for c in &mut self.clusters {
            c.objects.clear();
            c.detections.clear();
            c.object_mask = 0;
            c.detection_mask = 0;
        }
        let mut used = 0;
        let mut slot_of_root = vec![usize::MAX; objects + detections];
        for node in 0..objects + detections {
            let root = find(&mut parent, node);
            let is_pair_member = if node < objects {
                (0..detections).any(|j| self.log_pair[node * detections + j] > f64::NEG_INFINITY)
            } else {
                (0..objects)
                    .any(|i| self.log_pair[i * detections + node - objects] > f64::NEG_INFINITY)
            };
            if !is_pair_member {
                continue; // a singleton contributes a factor of 1
            }
            if slot_of_root[root] == usize::MAX {
                slot_of_root[root] = used;
                if self.clusters.len() == used {
                    self.clusters.push(Cluster::default());
                }
                used += 1;
            }
            let c = &mut self.clusters[slot_of_root[root]];
            if node < objects {
                c.objects.push(node as u32);
                c.object_mask |= 1 << node;
            } else {
                c.detections.push((node - objects) as u32);
                c.detection_mask |= 1 << (node - objects);
            }
        }
        self.clusters.truncate(used);
    }

    pub fn log_pair(&self, object: usize, detection: usize) -> f64 {
        self.log_pair[object * self.detections + detection]
    }

    pub fn clusters(&self) -> usize {
        self.clusters.len()
    }
}

/// One cluster's restricted problem, solved: its members, ratios and dynamic-programme tables.
/// A table keeps every problem solved this frame, so particles that share survivors and
/// detections on a cluster reuse it and only draw their sample.
#[derive(Clone, Debug, Default)]
struct Solved {
    /// The walked ("large") side is the detections, not the objects.
    transposed: bool,
    /// Walked members, then subset members (object or detection indices).
    large: Vec<u32>,
    small: Vec<u32>,
    /// `large × small` ratios.
    ratio: Vec<f64>,
    neighbours: Vec<Mask>,
    /// Scratch of [`Solved::plan`]: per subset member its walked neighbours, per walked member
    /// its neighbours not reached yet.
    columns: Vec<Mask>,
    fresh: Vec<u32>,
    order: Vec<usize>,
    domain: Vec<Mask>,
    offsets: Vec<usize>,
    table: Vec<f64>,
    /// `f_k = table_k · 2^{scale_k}`: a step whose values pass [`RESCALE_ABOVE`] is scaled down
    /// by a power of two (exactly), so long chains of strong pairs cannot overflow.
    scale: Vec<i32>,
    /// Index buffers of a programme step (see [`Solved::frontier`]).
    next_of: Vec<usize>,
    log_sum: f64,
    /// Beyond the exact limit, the sum is approximated and the sample is the best assignment,
    /// `best`: (large index, small index) pairs.
    approximate: bool,
    best: Vec<(usize, usize)>,
}

/// A step of the frontier programme whose largest value passes this is scaled down. A step
/// multiplies values by at most `1 + MAX_MEMBERS · e^MAX_LOG_RATIO < 2^80`, so nothing
/// overflows, and values never shrink going back (each includes the "unmatched" term).
const RESCALE_ABOVE: f64 = 1e150;

/// `2^e` for the exponents of [`Solved::scale`] differences (0 below the normal range).
#[inline]
fn pow2(e: i32) -> f64 {
    if e < -1022 {
        0.0
    } else {
        f64::from_bits(((e + 1023) as u64) << 52)
    }
}

/// Index of `mask`'s bits within `domain`'s set bits (a software `pext`).
#[inline]
fn compress(mask: Mask, domain: Mask) -> usize {
    let (mut d, mut out, mut bit) = (domain, 0usize, 0);
    while d != 0 {
        let low = d & d.wrapping_neg();
        if mask & low != 0 {
            out |= 1 << bit;
        }
        bit += 1;
        d &= d - 1;
    }
    out
}

fn bits(mask: Mask, members: &[u32]) -> impl Iterator<Item = u32> + '_ {
    members.iter().copied().filter(move |&m| mask >> m & 1 == 1)
}

impl Solved {
    fn value(&self, step: usize, used: Mask) -> f64 {
        self.table[self.offsets[step] + compress(used & self.domain[step], self.domain[step])]
    }

    /// Exact sum by a frontier dynamic programme: the walked members are taken in an order that
    /// keeps few subset members "open" (met before and needed after), and `f_k` depends on the
    /// used open members only. For the chain-like clusters of boxes in a row this is a handful of
    /// states per step instead of 2^s. False when a step would have more than [`EXACT_LIMIT`]
    /// open members.
    fn frontier(&mut self) -> bool {
        let (l, s) = (self.large.len(), self.small.len());
        self.neighbours.clear();
        for row in self.ratio.chunks_exact(s) {
            let mut n: Mask = 0;
            for (t, &r) in row.iter().enumerate() {
                if r > 0.0 {
                    n |= 1 << t;
                }
            }
            self.neighbours.push(n);
        }
        if !self.plan() {
            return false;
        }
        self.offsets.clear();
        let mut size = 0;
        for d in &self.domain {
            self.offsets.push(size);
            size += 1usize << d.count_ones();
        }
        // Every entry is written before it is read: no need to clear.
        if self.table.len() < size {
            self.table.resize(size, 0.0);
        }
        self.table[self.offsets[l]] = 1.0;
        self.scale.clear();
        self.scale.resize(l + 1, 0);
        // Index arithmetic of a step, without per-state `compress`/`expand`: the state index
        // `ci` of step k (bit b = the b-th open member is used) maps to the index of its used
        // members in step k + 1's domain (`next_of`), built from `ci` with its lowest bit
        // cleared; a free neighbour `t` adds its image to that index. Each state's sum adds the
        // neighbours' terms in neighbour order, neighbour by neighbour over all states.
        if self.next_of.len() < 1 << EXACT_LIMIT {
            self.next_of.resize(1 << EXACT_LIMIT, 0);
        }
        let next_of = &mut self.next_of;
        next_of[0] = 0;
        for k in (0..l).rev() {
            let member = self.order[k];
            let (d, next) = (self.domain[k], self.domain[k + 1]);
            let (here, there) = (self.offsets[k], self.offsets[k + 1]);
            // Bit of subset member `t` in a state index over `domain` (0 when not in it).
            let position = |domain: Mask, t: u32| -> usize {
                if domain >> t & 1 == 1 {
                    let below = if t == 0 {
                        0
                    } else {
                        domain & (Mask::MAX >> (128 - t))
                    };
                    1usize << below.count_ones()
                } else {
                    0
                }
            };
            let mut pos_image = [0usize; EXACT_LIMIT];
            let mut rest = d;
            let mut nd = 0;
            while rest != 0 {
                let t = rest.trailing_zeros();
                rest &= rest - 1;
                pos_image[nd] = position(next, t);
                nd += 1;
            }
            let n = 1usize << nd;
            for ci in 1..n {
                let low = ci & (ci - 1);
                next_of[ci] = next_of[low] | pos_image[ci.trailing_zeros() as usize];
            }
            let (done, later) = self.table.split_at_mut(there);
            let states = &mut done[here..here + n];
            let next_of = &next_of[..n];
            for (v, &q) in states.iter_mut().zip(next_of) {
                *v = later[q];
            }
            let row = &self.ratio[member * s..member * s + s];
            let mut rest = self.neighbours[member];
            while rest != 0 {
                let t = rest.trailing_zeros();
                rest &= rest - 1;
                let (r, step, open) = (row[t as usize], position(next, t), position(d, t));
                if open == 0 {
                    for (v, &q) in states.iter_mut().zip(next_of) {
                        *v += r * later[q + step];
                    }
                } else {
                    // States with the neighbour's bit clear: runs of `open` every `2 · open`.
                    for start in (0..n).step_by(2 * open) {
                        let run = start..start + open;
                        for (v, &q) in states[run.clone()].iter_mut().zip(&next_of[run]) {
                            *v += r * later[q + step];
                        }
                    }
                }
            }
            let max = states.iter().copied().fold(0.0, f64::max);
            self.scale[k] = self.scale[k + 1];
            if max > RESCALE_ABOVE && max.is_finite() {
                // max = m · 2^e with m in [1, 2): divide by 2^e, exactly.
                let e = ((max.to_bits() >> 52) & 0x7ff) as i32 - 1023;
                let down = pow2(-e);
                for v in states.iter_mut() {
                    *v *= down;
                }
                self.scale[k] += e;
            }
        }
        true
    }

    /// Orders the walked members and finds each step's open members: those reached before it
    /// and needed at or after it. Greedy: next is the member that reaches the fewest subset
    /// members not reached yet (the first such in index order), so few are open at once. False,
    /// early, when a step would have more than [`EXACT_LIMIT`] open members.
    fn plan(&mut self) -> bool {
        let (l, s) = (self.large.len(), self.small.len());
        // Per subset member, its walked neighbours; per walked member, its neighbours not
        // reached yet (kept up to date as members are taken).
        self.columns.clear();
        self.columns.resize(s, 0);
        self.fresh.clear();
        let mut after: Mask = 0;
        for (k, &n) in self.neighbours.iter().enumerate() {
            after |= n;
            self.fresh.push(n.count_ones());
            let mut rest = n;
            while rest != 0 {
                self.columns[rest.trailing_zeros() as usize] |= 1 << k;
                rest &= rest - 1;
            }
        }
        let mut remaining: Mask = if l == MAX_MEMBERS {
            Mask::MAX
        } else {
            (1 << l) - 1
        };
        self.order.clear();
        self.domain.clear();
        let mut reached: Mask = 0;
        while remaining != 0 {
            let open = reached & after;
            if open.count_ones() as usize > EXACT_LIMIT {
                return false;
            }
            self.domain.push(open);
            let (mut best, mut best_new) = (0, u32::MAX);
            let mut rest = remaining;
            while rest != 0 {
                let k = rest.trailing_zeros() as usize;
                rest &= rest - 1;
                if self.fresh[k] < best_new {
                    (best, best_new) = (k, self.fresh[k]);
                    if best_new == 0 {
                        break; // nothing can reach fewer
                    }
                }
            }
            remaining &= !(1 << best);
            self.order.push(best);
            let n = self.neighbours[best];
            let mut newly = n & !reached;
            reached |= n;
            while newly != 0 {
                let t = newly.trailing_zeros() as usize;
                newly &= newly - 1;
                let mut users = self.columns[t] & remaining;
                while users != 0 {
                    self.fresh[users.trailing_zeros() as usize] -= 1;
                    users &= users - 1;
                }
            }
            // Subset members no walked member still needs are closed.
            let mut rest = n;
            while rest != 0 {
                let t = rest.trailing_zeros() as usize;
                rest &= rest - 1;
                if self.columns[t] & remaining == 0 {
                    after &= !(1 << t);
                }
            }
        }
        self.domain.push(0);
        true
    }

    /// Draws a matching with probability ∝ Π r and writes it into `assigned` (per object).
    fn sample(&self, uniform: &mut dyn FnMut() -> f64, assigned: &mut [u32]) {
        let s = self.small.len();
        if self.transposed {
            for &y in &self.small {
                assigned[y as usize] = NONE;
            }
        } else {
            for &x in &self.large {
                assigned[x as usize] = NONE;
            }
        }
        let mut pair = |k: usize, t: usize| {
            let (x, y) = (self.large[k], self.small[t]);
            if self.transposed {
                assigned[y as usize] = x;
            } else {
                assigned[x as usize] = y;
            }
        };
        if self.approximate {
            for &(k, t) in &self.best {
                pair(k, t);
            }
            return;
        }
        if s == 1 {
            // Σ = 1 + Σ_k r_k: at most one walked member takes the single subset member.
            let sum = self.log_sum.exp();
            let mut u = uniform() * sum - 1.0;
            if u >= 0.0 {
                let mut chosen = self.large.len() - 1;
                for (k, &r) in self.ratio.iter().enumerate() {
                    u -= r;
                    if u < 0.0 {
                        chosen = k;
                        break;
                    }
                }
                pair(chosen, 0);
            }
            return;
        }
        let mut used: Mask = 0;
        for k in 0..self.large.len() {
            let member = self.order[k];
            // Values of step k + 1 in the units of step k.
            let step = pow2(self.scale[k + 1] - self.scale[k]);
            let here = self.value(k, used);
            let mut u = uniform() * here - step * self.value(k + 1, used);
            if u < 0.0 {
                continue;
            }
            let mut chosen = None;
            let mut free = self.neighbours[member] & !used;
            while free != 0 {
                let t = free.trailing_zeros() as usize;
                free &= free - 1;
                let mass = step * self.ratio[member * s + t] * self.value(k + 1, used | 1 << t);
                if mass > 0.0 {
                    chosen = Some(t);
                    u -= mass;
                    if u < 0.0 {
                        break;
                    }
                }
            }
            if let Some(t) = chosen {
                used |= 1 << t;
                pair(member, t);
            }
        }
    }
}

/// Buffers of the approximate path; tables hold everything else.
#[derive(Debug, Default)]
pub struct ClusterSolver {
    assignment: AssignmentSolver,
    cost: Vec<f64>,
    parent: Vec<usize>,
    rows: Vec<usize>,
    cols: Vec<usize>,
    link: Vec<usize>,
    tail: Vec<usize>,
    pairs: Vec<(usize, usize)>,
    /// Cluster problems too large to sum exactly, since creation.
    pub approximate: u64,
}

impl ClusterSolver {
    pub fn new() -> Self {
        Self::default()
    }

    /// `log Σ_θ Π r_ij` over the objects in `alive` and the detections in `included`, with the
    /// ratios of the table's offset number `offset`. With `sample`, also draws θ with
    /// probability ∝ Π r_ij (using `uniform`, one draw in [0, 1) per decision) and writes, for
    /// every alive object of a cluster, its detection (or [`NONE`]) into `assigned[object]`.
    pub fn log_sum(
        &mut self,
        table: &PairTable,
        alive: Mask,
        included: Mask,
        offset: usize,
        mut sample: Option<(&mut dyn FnMut() -> f64, &mut [u32])>,
    ) -> f64 {
        let mut total = 0.0;
        let mut memo = table.memo.borrow_mut();
        let mut pool = table.pool.borrow_mut();
        let (pool, pool_used) = &mut *pool;
        for (ci, c) in table.clusters.iter().enumerate() {
            let (a, z) = (alive & c.object_mask, included & c.detection_mask);
            if a == 0 || z == 0 {
                if let Some((_, assigned)) = sample.as_mut() {
                    for i in bits(a, &c.objects) {
                        assigned[i as usize] = NONE;
                    }
                }
                continue;
            }
            if a & (a - 1) == 0 && z & (z - 1) == 0 {
                // One object, one detection: Σ = 1 + r, sampled as `Solved::sample` would.
                let (i, j) = (a.trailing_zeros() as usize, z.trailing_zeros() as usize);
                let r = table.ratios[offset][i * table.detections + j];
                let log_sum = (1.0 + r).ln();
                total += log_sum;
                if let Some((uniform, assigned)) = sample.as_mut() {
                    assigned[i] = NONE;
                    let u = uniform() * log_sum.exp() - 1.0;
                    if u >= 0.0 {
                        assigned[i] = j as u32;
                    }
                }
                continue;
            }
            let key = (ci as u32, offset as u32, a, z);
            let index = match memo.get(&key) {
                Some(&k) => k as usize,
                None => {
                    let k = *pool_used;
                    *pool_used += 1;
                    if pool.len() < *pool_used {
                        pool.push(Solved::default());
                    }
                    self.solve(&mut pool[k], table, offset, a, z, c);
                    memo.insert(key, k as u32);
                    k
                }
            };
            let st = &pool[index];
            total += st.log_sum;
            if let Some((uniform, assigned)) = sample.as_mut() {
                st.sample(*uniform, assigned);
            }
        }
        total
    }

    fn solve(
        &mut self,
        st: &mut Solved,
        table: &PairTable,
        offset: usize,
        a: Mask,
        z: Mask,
        c: &Cluster,
    ) {
        st.approximate = false;
        let (na, nz) = (a.count_ones(), z.count_ones());
        // The smaller side is enumerated by subsets; the larger is walked.
        st.transposed = na < nz;
        st.large.clear();
        st.small.clear();
        if st.transposed {
            st.large.extend(bits(z, &c.detections));
            st.small.extend(bits(a, &c.objects));
        } else {
            st.large.extend(bits(a, &c.objects));
            st.small.extend(bits(z, &c.detections));
        }
        let ratios = &table.ratios[offset];
        st.ratio.clear();
        for &x in &st.large {
            for &y in &st.small {
                let (i, j) = if st.transposed { (y, x) } else { (x, y) };
                st.ratio
                    .push(ratios[i as usize * table.detections + j as usize]);
            }
        }
        if st.small.len() == 1 {
            st.log_sum = (1.0 + st.ratio.iter().sum::<f64>()).ln();
            return;
        }
        if st.frontier() {
            st.log_sum = st.table[st.offsets[0]].ln() + st.scale[0] as f64 * std::f64::consts::LN_2;
            return;
        }
        // Beyond the exact limit: the best assignment (pairs worth more than leaving both
        // unmatched) is the sample, and the sum is its term plus the terms of the matchings
        // that drop one of its pairs — a lower bound of the exact sum, like
        // `crate::core::association`'s approximation.
        self.approximate += 1;
        let (l, s) = (st.large.len(), st.small.len());
        self.best_assignment(&st.ratio, l, s, &mut st.best);
        let log_best: f64 = st.best.iter().map(|&(k, t)| st.ratio[k * s + t].ln()).sum();
        let drops: f64 = st
            .best
            .iter()
            .map(|&(k, t)| (-st.ratio[k * s + t].ln()).exp())
            .sum();
        st.log_sum = log_best + drops.ln_1p();
        st.approximate = true;
    }

    /// The best assignment of the walked members (`l`) to the subset members (`s`) over the
    /// pairs of the `l × s` ratios worth more than leaving both unmatched (`r > 1`), as
    /// (walked, subset) pairs sorted by walked member. The best assignment factorises over the
    /// connected components of those pairs, so each component is solved on its own, with its
    /// smaller side as rows and one "unmatched" column per row.
    fn best_assignment(
        &mut self,
        ratio: &[f64],
        l: usize,
        s: usize,
        best: &mut Vec<(usize, usize)>,
    ) {
        best.clear();
        // Union-find over walked members then subset members, joined by worthwhile pairs.
        let parent = &mut self.parent;
        parent.clear();
        parent.extend(0..l + s);
        fn find(parent: &mut [usize], mut i: usize) -> usize {
            while parent[i] != i {
                parent[i] = parent[parent[i]];
                i = parent[i];
            }
            i
        }
        for k in 0..l {
            for t in 0..s {
                if ratio[k * s + t] > 1.0 {
                    let (a, b) = (find(parent, k), find(parent, l + t));
                    if a != b {
                        parent[a.max(b)] = a.min(b);
                    }
                }
            }
        }
        // Components in order of their smallest walked member (the root is the smallest node),
        // each listed in node order: `link` chains a component's nodes from its root.
        self.link.clear();
        self.link.resize(l + s, usize::MAX);
        self.tail.clear();
        self.tail.resize(l + s, usize::MAX);
        for node in 0..l + s {
            let root = find(parent, node);
            if root != node {
                self.link[self.tail[root]] = node;
            }
            self.tail[root] = node;
        }
        for (root, _) in parent.iter().enumerate().take(l).filter(|&(k, &p)| k == p) {
            self.rows.clear();
            self.cols.clear();
            let mut node = root;
            while node != usize::MAX {
                if node < l {
                    self.rows.push(node);
                } else {
                    self.cols.push(node - l);
                }
                node = self.link[node];
            }
            if self.cols.is_empty() {
                continue; // no worthwhile pair
            }
            // Rows are the smaller side; `walked_rows` says which side that is.
            let walked_rows = self.rows.len() <= self.cols.len();
            let (rows, cols) = if walked_rows {
                (&self.rows, &self.cols)
            } else {
                (&self.cols, &self.rows)
            };
            let (nr, nc) = (rows.len(), cols.len());
            let width = nc + nr;
            self.cost.clear();
            for (q, &row) in rows.iter().enumerate() {
                for &col in cols {
                    let (k, t) = if walked_rows { (row, col) } else { (col, row) };
                    let r = ratio[k * s + t];
                    self.cost.push(if r > 1.0 { -r.ln() } else { FORBIDDEN });
                }
                // The row's own "unmatched" column.
                self.cost
                    .extend((0..nr).map(|d| if d == q { 0.0 } else { FORBIDDEN }));
            }
            // Every row can stay unmatched at cost 0: a complete assignment exists.
            if self
                .assignment
                .solve(nr, width, &self.cost, &mut self.pairs)
                .is_ok()
            {
                for &(q, col) in &self.pairs {
                    if col < nc && self.cost[q * width + col] < FORBIDDEN {
                        best.push(if walked_rows {
                            (rows[q], cols[col])
                        } else {
                            (cols[col], rows[q])
                        });
                    }
                }
            }
        }
        best.sort_unstable();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::Rng;

    /// Brute force: every one-to-one partial matching of the alive objects to the included
    /// detections, with its product of ratios.
    fn matchings(
        rows: &[usize],
        cols: &[usize],
        r: &dyn Fn(usize, usize) -> f64,
    ) -> Vec<(Vec<(usize, usize)>, f64)> {
        /// The enumeration's inputs, its partial matching and what it found.
        struct Walk<'a> {
            rows: &'a [usize],
            cols: &'a [usize],
            r: &'a dyn Fn(usize, usize) -> f64,
            used: Vec<bool>,
            pairs: Vec<(usize, usize)>,
            out: Vec<(Vec<(usize, usize)>, f64)>,
        }
        impl Walk<'_> {
            /// Every extension of the matching from row `k` on, the matching so far weighing
            /// `weight`.
            fn go(&mut self, k: usize, weight: f64) {
                if k == self.rows.len() {
                    self.out.push((self.pairs.clone(), weight));
                    return;
                }
                self.go(k + 1, weight);
                for c in 0..self.cols.len() {
                    let (i, j) = (self.rows[k], self.cols[c]);
                    let v = (self.r)(i, j);
                    if !self.used[c] && v > 0.0 {
                        self.used[c] = true;
                        self.pairs.push((i, j));
                        self.go(k + 1, weight * v);
                        self.pairs.pop();
                        self.used[c] = false;
                    }
                }
            }
        }
        let mut walk = Walk {
            rows,
            cols,
            r,
            used: vec![false; cols.len()],
            pairs: Vec::new(),
            out: Vec::new(),
        };
        walk.go(0, 1.0);
        walk.out
    }

    fn random_table(
        rng: &mut Rng,
        objects: usize,
        detections: usize,
        gate: f64,
        offset: f64,
    ) -> PairTable {
        let mut values = vec![f64::NEG_INFINITY; objects * detections];
        for v in &mut values {
            if rng.chance(gate) {
                *v = rng.uniform_in(-3.0, 3.0);
            }
        }
        let mut table = PairTable::default();
        table.rebuild(objects, detections, &[offset], |i, j| {
            values[i * detections + j]
        });
        table
    }

    fn members(mask: Mask, n: usize) -> Vec<usize> {
        (0..n).filter(|&k| mask >> k & 1 == 1).collect()
    }

    #[test]
    fn restricted_sums_match_brute_force_enumeration() {
        let mut rng = Rng::seed_from_u64(7);
        let mut solver = ClusterSolver::new();
        for case in 0..300 {
            let objects = 1 + rng.below(6) as usize;
            let detections = 1 + rng.below(6) as usize;
            let offset = rng.uniform_in(-1.0, 1.0);
            let table = random_table(&mut rng, objects, detections, 0.6, offset);
            let alive = (rng.next_u64() as Mask) & ((1 << objects) - 1);
            let included = (rng.next_u64() as Mask) & ((1 << detections) - 1);
            let got = solver.log_sum(&table, alive, included, 0, None);
            let again = solver.log_sum(&table, alive, included, 0, None);
            assert_eq!(got, again, "memoised value");
            let r = |i: usize, j: usize| {
                let v = table.log_pair(i, j);
                if v > f64::NEG_INFINITY {
                    (v + offset).exp()
                } else {
                    0.0
                }
            };
            let expected: f64 =
                matchings(&members(alive, objects), &members(included, detections), &r)
                    .iter()
                    .map(|(_, w)| w)
                    .sum();
            assert!(
                (got - expected.ln()).abs() < 1e-9 * (1.0 + expected.ln().abs()),
                "case {case}: {got} vs {}",
                expected.ln()
            );
        }
    }

    #[test]
    fn beyond_the_exact_limit_the_sample_is_the_best_assignment_of_the_whole_cluster() {
        // The component-by-component solve against one assignment over the whole cluster.
        let mut rng = Rng::seed_from_u64(5);
        let mut solver = ClusterSolver::new();
        let mut tested = 0;
        for case in 0..60 {
            let (objects, detections) = (20 + rng.below(10) as usize, 20 + rng.below(10) as usize);
            let table = random_table(&mut rng, objects, detections, 0.15, 0.0);
            if table.clusters() != 1 {
                continue; // the expected sum below is the whole table's
            }
            tested += 1;
            let (alive, included) = ((1 << objects) - 1, (1 << detections) - 1);
            let mut assigned = vec![NONE; objects];
            let before = solver.approximate;
            let mut draw = Rng::seed_from_u64(case);
            let mut uniform = || draw.uniform();
            let got = solver.log_sum(
                &table,
                alive,
                included,
                0,
                Some((&mut uniform, &mut assigned)),
            );
            assert!(solver.approximate > before, "case {case}: summed exactly");
            // Whole problem: objects as rows, detections then one "unmatched" column per object.
            let width = detections + objects;
            let mut cost = vec![FORBIDDEN; objects * width];
            for i in 0..objects {
                for j in 0..detections {
                    if table.log_pair(i, j) > 0.0 {
                        cost[i * width + j] = -table.log_pair(i, j);
                    }
                }
                cost[i * width + detections + i] = 0.0;
            }
            let best: Vec<(usize, usize)> =
                crate::core::assignment::solve_min(objects, width, &cost)
                    .unwrap()
                    .into_iter()
                    .filter(|&(i, j)| j < detections && cost[i * width + j] < FORBIDDEN)
                    .collect();
            let mut sampled: Vec<(usize, usize)> = (0..objects)
                .filter(|&i| assigned[i] != NONE)
                .map(|i| (i, assigned[i] as usize))
                .collect();
            sampled.sort_unstable();
            let value = |pairs: &[(usize, usize)]| -> f64 {
                pairs.iter().map(|&(i, j)| table.log_pair(i, j)).sum()
            };
            assert!(
                (value(&sampled) - value(&best)).abs() < 1e-9,
                "case {case}: {sampled:?} vs {best:?}"
            );
            // The sum: the best term and the terms dropping one of its pairs (a lower bound).
            let drops: f64 = best
                .iter()
                .map(|&(i, j)| (-table.log_pair(i, j)).exp())
                .sum();
            let expected = value(&best) + drops.ln_1p();
            assert!(
                (got - expected).abs() < 1e-9,
                "case {case}: {got} vs {expected}"
            );
        }
        assert!(tested >= 20, "{tested} single-cluster cases");
    }

    #[test]
    fn a_long_chain_of_strong_pairs_sums_without_overflow() {
        // Object i pairs with detections i and i + 1, every ratio e^45: the sum is near e^1350,
        // far past f64, so the programme's rescaling must carry it. Expected: a two-state
        // recursion in log space (state: detection i + 1 taken by object i).
        let (n, log_r) = (30, 45.0);
        let mut table = PairTable::default();
        table.rebuild(n, n + 1, &[0.0], |i, j| {
            if j == i || j == i + 1 {
                log_r
            } else {
                f64::NEG_INFINITY
            }
        });
        let log_add = |a: f64, b: f64| a.max(b) + (-(a - b).abs()).exp().ln_1p();
        let ln_1_plus_r = log_add(0.0, log_r);
        let (mut free, mut taken) = (ln_1_plus_r, log_r);
        for _ in 1..n {
            (free, taken) = (
                log_add(free + ln_1_plus_r, taken),
                log_add(free, taken) + log_r,
            );
        }
        let expected = log_add(free, taken);
        let mut solver = ClusterSolver::new();
        let got = solver.log_sum(&table, (1 << n) - 1, (1 << (n + 1)) - 1, 0, None);
        assert_eq!(solver.approximate, 0);
        assert!(expected > 1300.0);
        assert!(
            (got - expected).abs() < 1e-9 * expected,
            "{got} vs {expected}"
        );
    }

    #[test]
    fn sampled_associations_follow_their_probabilities() {
        let mut rng = Rng::seed_from_u64(11);
        let mut solver = ClusterSolver::new();
        for case in 0..12 {
            let objects = 1 + rng.below(4) as usize;
            let detections = 1 + rng.below(4) as usize;
            let table = random_table(&mut rng, objects, detections, 0.8, 0.0);
            let alive: Mask = (1 << objects) - 1;
            let included: Mask = (1 << detections) - 1;
            let r = |i: usize, j: usize| {
                let v = table.log_pair(i, j);
                if v > f64::NEG_INFINITY {
                    v.exp()
                } else {
                    0.0
                }
            };
            let all = matchings(&members(alive, objects), &members(included, detections), &r);
            let total: f64 = all.iter().map(|(_, w)| w).sum();
            let draws = 20_000;
            let mut counts = vec![0usize; all.len()];
            let mut assigned = vec![NONE; objects];
            let mut draw_rng = Rng::seed_from_u64(case);
            for _ in 0..draws {
                let mut uniform = || draw_rng.uniform();
                solver.log_sum(
                    &table,
                    alive,
                    included,
                    0,
                    Some((&mut uniform, &mut assigned)),
                );
                let mut pairs: Vec<(usize, usize)> = (0..objects)
                    .filter(|&i| assigned[i] != NONE)
                    .map(|i| (i, assigned[i] as usize))
                    .collect();
                pairs.sort();
                let k = all
                    .iter()
                    .position(|(p, _)| {
                        let mut p = p.clone();
                        p.sort();
                        p == pairs
                    })
                    .unwrap_or_else(|| {
                        panic!("case {case}: sampled {pairs:?} is not a gated matching")
                    });
                counts[k] += 1;
            }
            for (k, (_, w)) in all.iter().enumerate() {
                let p = w / total;
                let seen = counts[k] as f64 / draws as f64;
                let sd = (p * (1.0 - p) / draws as f64).sqrt();
                assert!(
                    (seen - p).abs() < 5.0 * sd + 1e-3,
                    "case {case}: matching {k} p {p} seen {seen}"
                );
            }
        }
    }
}
