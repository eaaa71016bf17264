//! Step 5 of a frame: the particles resampled into P_{k+1}. Their weights are summed per
//! cardinality slot and per source; the kept slots become the next bins, each key's Gaussian
//! moment-matched over the particles of the slot that hold it; and each key's existence (and
//! detection) is summed over all particles for the output frame.

use super::config::{OutputFrame, ParticleConfig};
use super::input::FrameBoxes;
use super::motion::{BoxState, Moments};
use super::particles::{Particles, SourceIndex};
use super::predict::Prior;
use super::state::{Bin, Component};
use crate::core::calibration::logit;

/// A key of the heaviest slot: the share of its weight that associates it with a box, and the
/// mean logit of those boxes' probabilities.
#[derive(Clone, Copy, Debug)]
pub(super) struct KeyDetection {
    pub key: u64,
    pub detected_share: f64,
    pub mean_logit: f64,
}

/// What the posterior reads of this frame.
pub(super) struct PosteriorContext<'a> {
    pub config: &'a ParticleConfig,
    pub index: SourceIndex,
    pub prior: &'a Prior,
    pub boxes: &'a FrameBoxes,
    pub particles: &'a Particles,
    /// The key of birth group 0.
    pub next_key: u64,
}

/// The frame's posterior (scratch: rebuilt every frame; the bin buffers are reused).
#[derive(Debug, Default)]
pub(super) struct Posterior {
    slot_of_cardinality: Vec<usize>,
    slot_cardinality: Vec<u32>,
    slot_weight: Vec<f64>,
    /// Per slot and source, the weight of the slot's particles that hold the source.
    source_weight: Vec<f64>,
    /// Per source, its index in `states` (`u32::MAX`: not computed yet); a dense scene has
    /// thousands of sources and few used, so the per-source slot is kept small.
    source_state: Vec<u32>,
    states: Vec<BoxState>,
    key_of_source: Vec<usize>,
    /// The frame's keys: the prior components', then one per birth group.
    pub keys: Vec<u64>,
    key_moments: Vec<Moments>,
    key_detected: Vec<f64>,
    /// Per key, Σ weight · logit(probability of the associated box).
    key_logit: Vec<f64>,
    /// Per key, its weight over all particles.
    pub key_existence: Vec<f64>,
    pub key_detected_total: Vec<f64>,
    pub key_logit_total: Vec<f64>,
    order: Vec<usize>,
    kept: Vec<usize>,
    members: Vec<usize>,
    /// The heaviest slot's keys.
    pub winner_detected: Vec<KeyDetection>,
    /// Bins of the frame before last, whose component lists are reused.
    pub spare_bins: Vec<Bin>,
    spare_lists: Vec<Vec<Component>>,
}

impl Posterior {
    /// Sums the particles' weights per cardinality slot (the posterior bins) and per slot and
    /// source; returns the number of slots.
    pub fn weigh_sources(&mut self, ctx: &PosteriorContext<'_>) -> usize {
        let particles = ctx.particles;
        let sources = ctx.index.count;
        let max_card = particles.cardinality.iter().copied().max().unwrap_or(0) as usize;
        self.slot_of_cardinality.clear();
        self.slot_of_cardinality.resize(max_card + 1, usize::MAX);
        self.slot_cardinality.clear();
        self.slot_weight.clear();
        for (&card, &w) in particles.cardinality.iter().zip(&particles.weight) {
            let slot = &mut self.slot_of_cardinality[card as usize];
            if *slot == usize::MAX {
                *slot = self.slot_cardinality.len();
                self.slot_cardinality.push(card);
                self.slot_weight.push(0.0);
            }
            self.slot_weight[*slot] += w;
        }
        let slots = self.slot_cardinality.len();
        self.source_weight.clear();
        self.source_weight.resize(slots * sources, 0.0);
        for (i, (&card, &w)) in particles
            .cardinality
            .iter()
            .zip(&particles.weight)
            .enumerate()
        {
            let slot = self.slot_of_cardinality[card as usize];
            for &src in particles.sources(i) {
                self.source_weight[slot * sources + src as usize] += w;
            }
        }
        slots
    }

    /// Gives every source its key's index (`keys`, `key_of_source`) and clears the per-key and
    /// per-source tables.
    pub fn assign_keys(&mut self, ctx: &PosteriorContext<'_>) {
        let index = ctx.index;
        self.keys.clear();
        self.key_of_source.clear();
        self.key_of_source.resize(index.count, usize::MAX);
        let key_index = |keys: &mut Vec<u64>, key: u64| match keys.iter().position(|&k| k == key) {
            Some(i) => i,
            None => {
                keys.push(key);
                keys.len() - 1
            }
        };
        for (ci, comp) in ctx.prior.predicted.iter().enumerate() {
            let k = key_index(&mut self.keys, comp.key);
            let sources = ci * index.per_component..(ci + 1) * index.per_component;
            self.key_of_source[sources].fill(k);
        }
        for (p, pass) in ctx.boxes.passes.iter().enumerate() {
            for (j, b) in pass.iter().enumerate() {
                let k = key_index(&mut self.keys, ctx.next_key + b.group as u64);
                self.key_of_source[index.birth_base + ctx.boxes.pass_base[p] + j] = k;
            }
        }
        let key_count = self.keys.len();
        self.source_state.clear();
        self.source_state.resize(index.count, u32::MAX);
        self.states.clear();
        for table in [
            &mut self.key_existence,
            &mut self.key_detected_total,
            &mut self.key_logit_total,
        ] {
            table.clear();
            table.resize(key_count, 0.0);
        }
    }

    /// The slots kept as bins of P_{k+1}: heaviest first, at most `max_bins`, the heaviest
    /// (the winner, first) always and the others above `min_bin_weight`.
    fn keep_slots(&mut self, config: &ParticleConfig, slots: usize) {
        self.order.clear();
        self.order.extend(0..slots);
        let (weight, cardinality) = (&self.slot_weight, &self.slot_cardinality);
        self.order.sort_by(|&a, &b| {
            weight[b]
                .total_cmp(&weight[a])
                .then(cardinality[a].cmp(&cardinality[b]))
        });
        let winner = self.order[0];
        self.kept.clear();
        self.kept.extend(
            self.order
                .iter()
                .copied()
                .take(config.max_bins)
                .filter(|&slot| slot == winner || weight[slot] >= config.min_bin_weight),
        );
    }

    /// The bins of P_{k+1}: the kept cardinality slots, each key's moment-matched Gaussian over
    /// the particles of the slot holding it; and, for the heaviest slot, each key's detected
    /// share and mean box logit (`winner_detected`).
    pub fn bins(&mut self, ctx: &PosteriorContext<'_>, slots: usize) -> Vec<Bin> {
        self.keep_slots(ctx.config, slots);
        let winner = self.kept[0];
        let mut new_bins = std::mem::take(&mut self.spare_bins);
        for bin in new_bins.drain(..) {
            self.spare_lists.push(bin.components);
        }
        self.winner_detected.clear();
        let kept = std::mem::take(&mut self.kept);
        for &slot in &kept {
            self.slot_moments(ctx, slot, slot == winner);
            let components = self.slot_components(slot, slot == winner);
            new_bins.push(Bin {
                weight: self.slot_weight[slot],
                components,
            });
        }
        self.kept = kept;
        new_bins
    }

    /// Each key's moments over the particles of `slot` that hold it, its detected weight and
    /// (for the winner) its box logits.
    fn slot_moments(&mut self, ctx: &PosteriorContext<'_>, slot: usize, winner: bool) {
        let index = ctx.index;
        let key_count = self.keys.len();
        self.key_moments.clear();
        self.key_moments.resize(key_count, Moments::default());
        self.key_detected.clear();
        self.key_detected.resize(key_count, 0.0);
        self.key_logit.clear();
        self.key_logit.resize(key_count, 0.0);
        for src in 0..index.count {
            let w = self.source_weight[slot * index.count + src];
            if w <= 0.0 {
                continue;
            }
            let state = self.source_state(ctx, src);
            let k = self.key_of_source[src];
            self.key_moments[k].add(w, &self.states[state]);
            if let Some(flat) = index.flat_box(src) {
                self.key_detected[k] += w;
                if winner {
                    self.key_logit[k] += w * logit(ctx.boxes.flat(flat).probability);
                }
            }
        }
    }

    /// The Gaussian of source `src` (its index in `states`), computed once a frame: the
    /// predicted component, updated with its box if it has one, or a birth at its box.
    fn source_state(&mut self, ctx: &PosteriorContext<'_>, src: usize) -> usize {
        let known = self.source_state[src];
        if known != u32::MAX {
            return known as usize;
        }
        let index = ctx.index;
        let state = if src < index.birth_base {
            let (ci, rest) = (src / index.per_component, src % index.per_component);
            let mut state = ctx.prior.predicted[ci].state;
            if rest > 0 {
                let m = &ctx.boxes.flat(rest - 1).measurement;
                state.update_with(m, ctx.config.outliers());
            }
            state
        } else {
            let m = &ctx.boxes.flat(src - index.birth_base).measurement;
            BoxState::born(m, ctx.config.birth_rate_std)
        };
        self.source_state[src] = self.states.len() as u32;
        self.states.push(state);
        self.states.len() - 1
    }

    /// The components of `slot`'s bin: its `cardinality` heaviest keys; for the winner, their
    /// detection (`winner_detected`).
    fn slot_components(&mut self, slot: usize, winner: bool) -> Vec<Component> {
        let key_count = self.keys.len();
        let card = self.slot_cardinality[slot] as usize;
        let moments = &self.key_moments;
        self.members.clear();
        self.members
            .extend((0..key_count).filter(|&k| moments[k].weight > 0.0));
        let keys = &self.keys;
        self.members.sort_by(|&a, &b| {
            moments[b]
                .weight
                .total_cmp(&moments[a].weight)
                .then(keys[a].cmp(&keys[b]))
        });
        self.members.truncate(card);
        let mut components = self.spare_lists.pop().unwrap_or_default();
        components.clear();
        for &k in &self.members {
            if let Some(state) = moments[k].gaussian() {
                components.push(Component {
                    key: keys[k],
                    state,
                });
            }
            if winner {
                let detected = self.key_detected[k];
                let mean_logit = if detected > 0.0 {
                    self.key_logit[k] / detected
                } else {
                    0.0
                };
                self.winner_detected.push(KeyDetection {
                    key: keys[k],
                    detected_share: detected / moments[k].weight,
                    mean_logit,
                });
            }
        }
        components
    }

    /// Each key's existence over all particles (and, for the marginal output, its detected
    /// weight and box logits).
    pub fn existence(&mut self, ctx: &PosteriorContext<'_>, slots: usize) {
        let index = ctx.index;
        let marginal = ctx.config.output == OutputFrame::Marginal;
        for slot in 0..slots {
            for src in 0..index.count {
                let w = self.source_weight[slot * index.count + src];
                if w <= 0.0 {
                    continue;
                }
                let k = self.key_of_source[src];
                self.key_existence[k] += w;
                if let Some(flat) = index.flat_box(src) {
                    // Read by the marginal output and by the online p_D.
                    self.key_detected_total[k] += w;
                    if marginal {
                        self.key_logit_total[k] += w * logit(ctx.boxes.flat(flat).probability);
                    }
                }
            }
        }
    }

    /// The index in `keys` of source `src`'s key.
    pub fn key_of(&self, src: usize) -> usize {
        self.key_of_source[src]
    }

    /// A key's existence over all particles, at most 1 (0 for a key not of this frame).
    pub fn existence_of(&self, key: u64) -> f64 {
        self.keys
            .iter()
            .position(|&k| k == key)
            .map_or(0.0, |k| self.key_existence[k].min(1.0))
    }
}
