//! Steps 1–2 of a frame: each bin's components predicted over the time step (objects whose box
//! left the image die), and the pair tables of every (bin, pass).

use super::clusters::{Mask, PairTable, MAX_MEMBERS};
use super::config::ParticleConfig;
use super::input::FrameBoxes;
use super::motion::{CX, CY, H, W};
use super::particles::WeightTerms;
use super::state::{Bin, Component, ImageSize};

/// The predicted P_k of this frame (scratch: rebuilt every frame).
#[derive(Debug, Default)]
pub(super) struct Prior {
    /// Every bin's predicted components, bin after bin.
    pub predicted: Vec<Component>,
    /// Where each bin's components start in `predicted`, and the end.
    pub bin_base: Vec<usize>,
    /// Per bin, its components whose box is still in the image.
    pub bin_alive: Vec<Mask>,
    /// Per (bin, pass), `bin * passes + pass`.
    pub tables: Vec<PairTable>,
}

impl Prior {
    /// Bins of the prior.
    pub fn bins(&self) -> usize {
        self.bin_base.len().saturating_sub(1)
    }

    /// Step 1: predicts each bin's components over `dt_s` and marks which are still in the
    /// image (the others die). At most [`MAX_MEMBERS`] components of a bin are carried.
    pub fn predict(&mut self, bins: &[Bin], config: &ParticleConfig, image: ImageSize, dt_s: f64) {
        self.predicted.clear();
        self.bin_base.clear();
        self.bin_alive.clear();
        let accel = [
            config.acceleration_std_position,
            config.acceleration_std_size,
        ];
        let min_size = image.pixel();
        for bin in bins {
            self.bin_base.push(self.predicted.len());
            let mut alive: Mask = 0;
            for (k, comp) in bin.components.iter().take(MAX_MEMBERS).enumerate() {
                let mut state = comp.state;
                state.predict(dt_s, accel, min_size, config.motion);
                let (cx, cy) = (state.axes[CX].position(), state.axes[CY].position());
                let (w, h) = (state.axes[W].position(), state.axes[H].position());
                let inside = cx + w / 2.0 > 0.0
                    && cx - w / 2.0 < 1.0
                    && cy + h / 2.0 > 0.0
                    && cy - h / 2.0 < 1.0;
                if inside {
                    alive |= 1 << k;
                }
                self.predicted.push(Component {
                    key: comp.key,
                    state,
                });
            }
            self.bin_alive.push(alive);
        }
        self.bin_base.push(self.predicted.len());
    }

    /// Step 2: the pair tables per (bin, pass), with the ratios of the particles' own
    /// likelihood (offset 0) and of the evidence with survival marginalised (offset 1).
    pub fn build_tables(
        &mut self,
        boxes: &FrameBoxes,
        config: &ParticleConfig,
        terms: &WeightTerms,
    ) {
        let passes = boxes.passes.len().max(1);
        let outliers = config.outliers();
        let bins = self.bins();
        self.tables.resize_with(bins * passes, PairTable::default);
        for b in 0..bins {
            let comps = &self.predicted[self.bin_base[b]..self.bin_base[b + 1]];
            for p in 0..passes {
                let pass = boxes.pass(p);
                self.tables[b * passes + p].rebuild(
                    comps.len(),
                    pass.len(),
                    &terms.offsets,
                    |i, j| {
                        comps[i].state.gated_log_likelihood(
                            &pass[j].measurement,
                            config.gate_mahalanobis2,
                            outliers,
                        )
                    },
                );
            }
        }
    }

    /// The pair table of bin `b` and pass `p` (of `passes`).
    pub fn table(&self, b: usize, p: usize, passes: usize) -> &PairTable {
        &self.tables[b * passes + p]
    }
}
