//! Steps 3–4 of a frame: the N particles. Each takes a prior bin by systematic sampling of the
//! bin weights, draws its survivors and its detection set, then its association from the exact
//! posterior, and its births from the boxes left over; its weight is the multi-object likelihood
//! (over the evidence of its set, with per-set weighting). A particle is recorded as the list
//! of its objects' sources (see [`SourceIndex`]).

use super::clusters::{ClusterSolver, Mask, NONE};
use super::config::{ParticleConfig, SetMode, Weighting};
use super::input::FrameBoxes;
use super::predict::Prior;
use super::rates::Rates;
use super::state::Bin;
use crate::core::association::log_add;
use crate::core::rng::Rng;

/// The per-frame constants of the particle weights (docs/PARTICLE.md, step 4).
pub(super) struct WeightTerms {
    /// `ln(κ + β)`: a box that no object explains.
    pub ln_unassociated: f64,
    /// `ln(1 − p_D)`: an object that is not detected.
    pub ln_miss: f64,
    /// `ln(1 − p_S p_D)`: the same with survival marginalised (the per-set evidence).
    pub ln_miss_eff: f64,
    /// The pair tables' offsets `ln p_D − ln(1 − p_D) − ln(κ + β)`, and the same with `p_S p_D`.
    pub offsets: [f64; 2],
    /// `β / (κ + β)`: the share of unassociated boxes that are births.
    pub birth_share: f64,
}

impl WeightTerms {
    /// The terms under the frame's p_D and κ (`rates`: the configured values, or their online
    /// estimates, [`super::rates`]).
    pub fn of(c: &ParticleConfig, rates: Rates) -> Self {
        let (detection, clutter) = (rates.detection, rates.clutter_per_frame);
        let ln_unassociated = (clutter + c.birth_per_frame).ln();
        let ln_miss = (1.0 - detection).ln();
        let offset = detection.ln() - ln_miss - ln_unassociated;
        let pd_eff = c.survival * detection;
        let ln_miss_eff = (1.0 - pd_eff).ln();
        let offset_eff = pd_eff.ln() - ln_miss_eff - ln_unassociated;
        WeightTerms {
            ln_unassociated,
            ln_miss,
            ln_miss_eff,
            offsets: [offset, offset_eff],
            birth_share: c.birth_per_frame / (clutter + c.birth_per_frame),
        }
    }
}

/// How a frame's posterior sources are numbered: per predicted component, `per_component`
/// sources ("missed", then each box of any pass), then from `birth_base` one birth per box;
/// `count` in all.
#[derive(Clone, Copy, Debug)]
pub(super) struct SourceIndex {
    pub per_component: usize,
    pub birth_base: usize,
    pub count: usize,
}

impl SourceIndex {
    pub fn of(components: usize, total_boxes: usize) -> Self {
        let per_component = 1 + total_boxes;
        let birth_base = components * per_component;
        SourceIndex {
            per_component,
            birth_base,
            count: birth_base + total_boxes,
        }
    }

    /// The flat box index (over all passes) that source `src` associates with its object, if
    /// any: "missed" sources have none.
    pub fn flat_box(&self, src: usize) -> Option<usize> {
        if src >= self.birth_base {
            Some(src - self.birth_base)
        } else {
            (src % self.per_component).checked_sub(1)
        }
    }
}

/// What drawing the particles reads.
pub(super) struct DrawContext<'a> {
    pub config: &'a ParticleConfig,
    pub terms: &'a WeightTerms,
    /// P_k's bins (their weights).
    pub bins: &'a [Bin],
    pub prior: &'a Prior,
    pub boxes: &'a FrameBoxes,
    pub index: SourceIndex,
}

impl DrawContext<'_> {
    fn passes(&self) -> usize {
        self.boxes.passes.len().max(1)
    }
}

/// The evidence of one detection set of one pass under the predicted P_k (per-set weighting).
#[derive(Clone, Copy, Debug)]
struct SetEvidence {
    pass: usize,
    included: Mask,
    log_evidence: f64,
}

/// The frame's particles (scratch: rebuilt every frame).
#[derive(Debug, Default)]
pub(super) struct Particles {
    pub solver: ClusterSolver,
    /// Per component of the particle's bin, its detection (or [`NONE`]).
    assigned: Vec<u32>,
    /// Per particle: log-weight, then (after [`Particles::normalise`]) normalised weight.
    pub weight: Vec<f64>,
    /// Per particle, its number of objects.
    pub cardinality: Vec<u32>,
    /// Where each particle's sources start in `entries`, and the end.
    pub entry_start: Vec<usize>,
    pub entries: Vec<u32>,
    /// Per particle, the boxes of its set that no object explains (clutter or births).
    unassociated: Vec<u32>,
    /// Per particle, its pass and its detection set.
    pub sets: Vec<(usize, Mask)>,
    evidence_cache: Vec<SetEvidence>,
}

/// Systematic sampling of the bins by weight: particle `i` takes the bin whose cumulative
/// weight first exceeds `(u + i) / N`.
struct SystematicBins<'a> {
    bins: &'a [Bin],
    total: f64,
    start: f64,
    n: f64,
    bin: usize,
    cumulative: f64,
}

impl<'a> SystematicBins<'a> {
    fn new(bins: &'a [Bin], n: usize, uniform: f64) -> Self {
        let total: f64 = bins.iter().map(|b| b.weight).sum();
        SystematicBins {
            bins,
            total,
            start: uniform / n as f64,
            n: n as f64,
            bin: 0,
            cumulative: bins[0].weight / total,
        }
    }

    /// The bin of particle `i` (called for `i` = 0, 1, … in turn).
    fn bin_of(&mut self, i: usize) -> usize {
        let target = self.start + i as f64 / self.n;
        while target >= self.cumulative && self.bin + 1 < self.bins.len() {
            self.bin += 1;
            self.cumulative += self.bins[self.bin].weight / self.total;
        }
        self.bin
    }
}

impl Particles {
    /// Steps 3–4: draws the N particles, writing their log-weights and sources.
    pub fn draw(&mut self, ctx: &DrawContext<'_>, rng: &mut Rng) {
        self.weight.clear();
        self.cardinality.clear();
        self.entry_start.clear();
        self.entries.clear();
        self.unassociated.clear();
        self.sets.clear();
        self.evidence_cache.clear();
        let n = ctx.config.particles;
        let mut systematic = SystematicBins::new(ctx.bins, n, rng.uniform());
        for i in 0..n {
            let b = systematic.bin_of(i);
            let p = match ctx.config.detection_sets {
                SetMode::MonteCarlo => i % ctx.passes(),
                _ => 0,
            };
            let alive = survivors(ctx, b, rng);
            let included = detection_set(ctx.config, ctx.boxes, p, rng);
            self.sets.push((p, included));
            let mut log_w = self.associate(ctx, b, p, alive, included, rng);
            if ctx.config.weighting == Weighting::PerSet {
                log_w -= self.set_evidence(ctx, p, included);
            }
            self.record_sources(ctx, b, p, alive, included, rng);
            self.weight.push(log_w);
        }
        self.entry_start.push(self.entries.len());
    }

    /// Draws the particle's association from its exact posterior (into `assigned`) and returns
    /// its log-likelihood.
    fn associate(
        &mut self,
        ctx: &DrawContext<'_>,
        b: usize,
        p: usize,
        alive: Mask,
        included: Mask,
        rng: &mut Rng,
    ) -> f64 {
        let count = ctx.prior.bin_base[b + 1] - ctx.prior.bin_base[b];
        self.assigned.clear();
        self.assigned.resize(count, NONE);
        let table = ctx.prior.table(b, p, ctx.passes());
        let mut uniform = || rng.uniform();
        let log_sum = self.solver.log_sum(
            table,
            alive,
            included,
            0,
            Some((&mut uniform, &mut self.assigned)),
        );
        alive.count_ones() as f64 * ctx.terms.ln_miss
            + included.count_ones() as f64 * ctx.terms.ln_unassociated
            + log_sum
    }

    /// The evidence of pass `p`'s set `included` under the predicted P_k, with survival
    /// marginalised; particles with the same set share it.
    fn set_evidence(&mut self, ctx: &DrawContext<'_>, p: usize, included: Mask) -> f64 {
        let cached = self
            .evidence_cache
            .iter()
            .find(|e| e.pass == p && e.included == included);
        if let Some(e) = cached {
            return e.log_evidence;
        }
        let total_bin_weight: f64 = ctx.bins.iter().map(|b| b.weight).sum();
        let included_count = included.count_ones() as f64;
        let mut total = f64::NEG_INFINITY;
        for (bb, prior) in ctx.bins.iter().enumerate() {
            let table = ctx.prior.table(bb, p, ctx.passes());
            let all = ctx.prior.bin_alive[bb];
            let log_l = all.count_ones() as f64 * ctx.terms.ln_miss_eff
                + included_count * ctx.terms.ln_unassociated
                + self.solver.log_sum(table, all, included, 1, None);
            total = log_add(total, (prior.weight / total_bin_weight).ln() + log_l);
        }
        self.evidence_cache.push(SetEvidence {
            pass: p,
            included,
            log_evidence: total,
        });
        total
    }

    /// Records the particle's objects as sources: each survivor missed or with its box, then
    /// a birth, with the birth share, for every box of its set left unassociated.
    fn record_sources(
        &mut self,
        ctx: &DrawContext<'_>,
        b: usize,
        p: usize,
        alive: Mask,
        included: Mask,
        rng: &mut Rng,
    ) {
        let index = ctx.index;
        let base = ctx.prior.bin_base[b];
        let start = self.entries.len();
        self.entry_start.push(start);
        // Read only when the pass has boxes (a frame may have no pass at all).
        let pass_base = || ctx.boxes.pass_base[p];
        let mut used: Mask = 0;
        for (k, &j) in self.assigned.iter().enumerate() {
            if alive >> k & 1 == 0 {
                continue;
            }
            let outcome = if j == NONE {
                0
            } else {
                used |= 1 << j;
                1 + pass_base() + j as usize
            };
            self.entries
                .push(((base + k) * index.per_component + outcome) as u32);
        }
        let unassociated = included & !used;
        self.unassociated.push(unassociated.count_ones());
        for j in 0..ctx.boxes.pass(p).len() {
            if unassociated >> j & 1 == 1 && rng.chance(ctx.terms.birth_share) {
                self.entries
                    .push((index.birth_base + pass_base() + j) as u32);
            }
        }
        self.cardinality.push((self.entries.len() - start) as u32);
    }

    /// Log-weights to normalised weights (all equal when none is finite).
    pub fn normalise(&mut self) {
        let log_weights = &mut self.weight;
        let max = log_weights
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        let mut sum = 0.0;
        for w in log_weights.iter_mut() {
            *w = if max.is_finite() {
                (*w - max).exp()
            } else {
                1.0
            };
            sum += *w;
        }
        for w in log_weights.iter_mut() {
            *w /= sum;
        }
    }

    /// The expected number of boxes of the particle's set that no object explains (clutter or
    /// births), under the normalised weights (after [`Particles::normalise`]).
    pub fn unexplained(&self) -> f64 {
        self.weight
            .iter()
            .zip(&self.unassociated)
            .map(|(w, &u)| w * f64::from(u))
            .sum()
    }

    /// The sources of particle `i`.
    pub fn sources(&self, i: usize) -> &[u32] {
        &self.entries[self.entry_start[i]..self.entry_start[i + 1]]
    }
}

/// The particle's survivors among bin `b`'s objects still in the image, each with p_S.
fn survivors(ctx: &DrawContext<'_>, b: usize, rng: &mut Rng) -> Mask {
    let count = ctx.prior.bin_base[b + 1] - ctx.prior.bin_base[b];
    let in_image = ctx.prior.bin_alive[b];
    let survival = ctx.config.survival;
    let mut alive: Mask = 0;
    for k in 0..count {
        if in_image >> k & 1 == 1 && (survival >= 1.0 || rng.chance(survival)) {
            alive |= 1 << k;
        }
    }
    alive
}

/// The particle's detection set among pass `p`'s boxes ([`SetMode`]).
fn detection_set(config: &ParticleConfig, boxes: &FrameBoxes, p: usize, rng: &mut Rng) -> Mask {
    let mut included: Mask = 0;
    for (j, bx) in boxes.pass(p).iter().enumerate() {
        let keep = match config.detection_sets {
            SetMode::Threshold { .. } => true,
            SetMode::Stochastic | SetMode::MonteCarlo => rng.chance(bx.probability),
        };
        if keep {
            included |= 1 << j;
        }
    }
    included
}
