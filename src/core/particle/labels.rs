//! Step 6 of a frame, second half: IDs and label memory. Candidates that pass the report gates
//! get an ID (their own, a remembered track's they take the place of, or a new one from the
//! session's [`IdSource`]), every reported track is remembered for `label_memory_s`, and the
//! components of the other bins that overlap a labelled track take its key.

use serde::{Deserialize, Serialize};

use super::config::{OutputFrame, ParticleConfig};
use super::motion::BoxState;
use super::output::{pixels, report, Candidate, ReportOf};
use super::posterior::Posterior;
use super::state::{Bin, Component, ImageSize};
use super::tracker::TrackReport;
use crate::core::geometry::{iou, BoxCxcywh, BoxXyxy};

/// Public track IDs of a session: increasing, never reused; shared by the session's filters.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct IdSource {
    next: u64,
}

impl IdSource {
    pub fn new() -> Self {
        IdSource { next: 1 }
    }

    fn take(&mut self) -> u64 {
        let id = self.next.max(1);
        self.next = id + 1;
        id
    }
}

/// What the tracker knows of a key held by some bin.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct TrackMeta {
    pub key: u64,
    pub id: Option<u64>,
    pub born_step: u64,
    pub hits: u32,
    pub missed: u32,
    /// Confidence score (log-odds, see `ParticleConfig::report_min_score`).
    pub score: f64,
}

/// A reported track's label, kept `label_memory_s` past its last report.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct Remembered {
    pub id: u64,
    /// Its state at the last report, predicted to the current frame.
    pub state: BoxState,
    /// Its box at the last report, in pixels, clipped to the image. A new track is matched
    /// against this box too: a young track's velocity, or a box cut by the border, can send the
    /// prediction far off, and an object that stopped while unseen is where it was last seen.
    pub last_px: BoxXyxy,
    /// Seconds since the last report.
    pub unseen_s: f64,
    pub born_step: u64,
    pub hits: u32,
    pub score: f64,
}

/// The tracks' metadata and the label memory (part of the tracker's state).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub(super) struct Labels {
    /// One per key held by some bin.
    pub tracks: Vec<TrackMeta>,
    pub memory: Vec<Remembered>,
}

/// A candidate that passed the report gates.
#[derive(Clone, Copy, Debug)]
struct Pending {
    /// Index into the candidates.
    candidate: usize,
    /// Index into `Labels::tracks`.
    track: usize,
    existence: f64,
    detected: bool,
}

/// A labelled track of the output frame, whose key an overlapping component may take.
#[derive(Clone, Copy, Debug)]
struct Labelled {
    key: u64,
    bbox_px: BoxCxcywh,
}

/// The output stage's buffers (scratch: rebuilt every frame).
#[derive(Debug, Default)]
pub(super) struct Reporting {
    pub candidates: Vec<Candidate>,
    pending: Vec<Pending>,
    /// IDs held by the keys reported this frame.
    holding: Vec<u64>,
    labelled: Vec<Labelled>,
    /// The frame's reports, by ID.
    pub reports: Vec<TrackReport>,
}

/// What reporting reads of this frame.
pub(super) struct ReportContext<'a> {
    pub config: &'a ParticleConfig,
    pub image: ImageSize,
    /// Frames stepped before this one.
    pub steps: u64,
    pub posterior: &'a Posterior,
}

impl Labels {
    /// Predicts the remembered tracks over `dt_s` and forgets those unseen for longer than
    /// `label_memory_s`.
    pub fn predict_memory(&mut self, config: &ParticleConfig, image: ImageSize, dt_s: f64) {
        let accel = [
            config.acceleration_std_position,
            config.acceleration_std_size,
        ];
        for m in &mut self.memory {
            m.state.predict(dt_s, accel, image.pixel(), config.motion);
            m.unseen_s += dt_s;
        }
        self.memory.retain(|m| m.unseen_s <= config.label_memory_s);
    }

    /// Reports the candidates (`out.candidates`) that pass the report gates into
    /// `out.reports`, by ID, and remembers every reported track.
    pub fn report(&mut self, out: &mut Reporting, ctx: &ReportContext<'_>, ids: &mut IdSource) {
        out.reports.clear();
        out.pending.clear();
        for (ci, candidate) in out.candidates.iter().enumerate() {
            out.pending.extend(self.judge(ci, candidate, ctx));
        }
        // Tracks that already have an ID are reported first, so that a new track can take over
        // the ID of a remembered one that is not reported this frame.
        let tracks = &self.tracks;
        out.pending.sort_by_key(|p| tracks[p.track].id.is_none());
        // The IDs that keys reported this frame hold already: not to be handed to another.
        out.holding.clear();
        out.holding
            .extend(out.pending.iter().filter_map(|p| tracks[p.track].id));
        for p in &out.pending {
            let comp = out.candidates[p.candidate].component;
            let own = pixels(&comp.state, ctx.image).to_xywh().to_xyxy();
            let id = self.give_id(p.track, &own, &mut out.holding, ctx, ids);
            let meta = &self.tracks[p.track];
            let of = ReportOf {
                id,
                existence: p.existence,
                meta,
                detected: p.detected,
            };
            out.reports
                .push(report(of, &comp.state, ctx.steps, ctx.image));
            self.remember(id, p.track, &comp, &own, ctx.image);
        }
        out.reports.sort_by_key(|r| r.id);
    }

    /// Updates the candidate's track (hits, misses, score; a new one for a new key) and
    /// returns it as pending if it passes the report gates.
    fn judge(
        &mut self,
        candidate: usize,
        c: &Candidate,
        ctx: &ReportContext<'_>,
    ) -> Option<Pending> {
        let config = ctx.config;
        let key = c.component.key;
        let detected = c.detected_share >= config.report_detected_share;
        let track = match self.tracks.iter().position(|m| m.key == key) {
            Some(i) => i,
            None => {
                self.tracks.push(TrackMeta {
                    key,
                    id: None,
                    born_step: ctx.steps,
                    hits: 0,
                    missed: 0,
                    score: 0.0,
                });
                self.tracks.len() - 1
            }
        };
        let meta = &mut self.tracks[track];
        if detected {
            meta.hits += 1;
            meta.missed = 0;
        } else {
            meta.missed += 1;
        }
        meta.score = config.score_decay * meta.score
            + c.detected_share * c.mean_logit
            + (1.0 - c.detected_share) * config.score_miss;
        let scored = config.report_min_score.is_none_or(|m| meta.score >= m);
        let existence = ctx.posterior.existence_of(key);
        // Once reported, a track stays confirmed: min_hits gates only its start.
        let confirmed = meta.id.is_some() || meta.hits >= config.report_min_hits;
        let reported = existence >= config.report_existence
            && meta.missed <= config.report_max_missed
            && confirmed
            && scored;
        reported.then_some(Pending {
            candidate,
            track,
            existence,
            detected,
        })
    }

    /// The ID a reported track is reported under: a remembered track's it takes the place of,
    /// else its own, else a new one.
    fn give_id(
        &mut self,
        track: usize,
        own: &BoxXyxy,
        holding: &mut Vec<u64>,
        ctx: &ReportContext<'_>,
        ids: &mut IdSource,
    ) -> u64 {
        let successor = match self.tracks[track].id {
            // A new track: any remembered one not reported this frame.
            None => self.heir(own, holding, ctx, |m| m.unseen_s > 0.0),
            // A key that comes back where a track reported more recently is not reported now:
            // two keys of one object, the heaviest bin switching between them. The track keeps
            // the ID it was reported under last.
            Some(own_id) => {
                let own_unseen_s = self
                    .memory
                    .iter()
                    .find(|m| m.id == own_id)
                    .map_or(f64::INFINITY, |m| m.unseen_s);
                self.heir(own, holding, ctx, |m| {
                    m.unseen_s > 0.0 && m.unseen_s < own_unseen_s
                })
            }
        };
        match (successor, self.tracks[track].id) {
            (Some(i), _) => self.take_over(track, i, holding),
            (None, Some(id)) => id,
            (None, None) => {
                let id = ids.take();
                self.tracks[track].id = Some(id);
                holding.push(id);
                id
            }
        }
    }

    /// The remembered track (index into `memory`) that a track whose box is `own` takes the
    /// place of, if any, among those `eligible` and not held this frame.
    fn heir(
        &self,
        own: &BoxXyxy,
        holding: &[u64],
        ctx: &ReportContext<'_>,
        eligible: impl Fn(&Remembered) -> bool,
    ) -> Option<usize> {
        let (sw, sh) = (ctx.image.width_px, ctx.image.height_px);
        self.memory
            .iter()
            .enumerate()
            .filter(|(_, m)| eligible(m) && !holding.contains(&m.id))
            // Only the part of the predicted box inside the image can be seen: a near car
            // leaving through a border shows a shrinking part of a growing box.
            .map(|(i, m)| {
                let visible = pixels(&m.state, ctx.image)
                    .to_xywh()
                    .to_xyxy()
                    .clipped_to(sw, sh);
                (i, m, visible)
            })
            // An object whose visible part is less than half what was last seen of it has
            // left: its ID must not pass to the next car that reaches the same border.
            .filter(|(_, m, visible)| visible.area() >= 0.5 * m.last_px.area())
            .map(|(i, m, visible)| (iou(own, &visible).max(iou(own, &m.last_px)), i))
            .filter(|(o, _)| *o >= ctx.config.label_memory_iou)
            .max_by(|a, b| a.0.total_cmp(&b.0).then(b.1.cmp(&a.1)))
            .map(|(_, i)| i)
    }

    /// Track `track` takes remembered track `i`'s ID, age, hits and score; the key that held
    /// the ID gives it up (it may take it back later). Returns the ID.
    fn take_over(&mut self, track: usize, i: usize, holding: &mut Vec<u64>) -> u64 {
        let m = self.memory[i];
        for other in self.tracks.iter_mut().filter(|o| o.id == Some(m.id)) {
            other.id = None;
        }
        let meta = &mut self.tracks[track];
        if let Some(given_up) = meta.id {
            holding.retain(|&h| h != given_up);
        }
        meta.born_step = meta.born_step.min(m.born_step);
        meta.hits += m.hits;
        meta.score = meta.score.max(m.score);
        meta.id = Some(m.id);
        holding.push(m.id);
        m.id
    }

    /// Remembers a track reported under `id` this frame.
    fn remember(
        &mut self,
        id: u64,
        track: usize,
        comp: &Component,
        own: &BoxXyxy,
        image: ImageSize,
    ) {
        let meta = &self.tracks[track];
        let remembered = Remembered {
            id,
            state: comp.state,
            last_px: own.clipped_to(image.width_px, image.height_px),
            unseen_s: 0.0,
            born_step: meta.born_step,
            hits: meta.hits,
            score: meta.score,
        };
        match self.memory.iter_mut().find(|m| m.id == id) {
            Some(m) => *m = remembered,
            None => self.memory.push(remembered),
        }
    }

    /// Whether a key holds an ID.
    fn is_labelled(&self, key: u64) -> bool {
        self.tracks.iter().any(|m| m.key == key && m.id.is_some())
    }

    /// Labels for the bins not reported from: an unreported component overlapping a labelled
    /// track takes its key (the paper's "a sampled object close to a labelled object takes its
    /// label").
    pub fn relabel(
        &self,
        out: &mut Reporting,
        config: &ParticleConfig,
        image: ImageSize,
        new_bins: &mut [Bin],
    ) {
        out.labelled.clear();
        out.labelled.extend(
            out.candidates
                .iter()
                .filter(|c| self.is_labelled(c.component.key))
                .map(|c| Labelled {
                    key: c.component.key,
                    bbox_px: pixels(&c.component.state, image),
                }),
        );
        let first_relabelled = match config.output {
            OutputFrame::Marginal => 0,
            OutputFrame::MapBin => 1,
        };
        for bin in new_bins.iter_mut().skip(first_relabelled) {
            for k in 0..bin.components.len() {
                if self.is_labelled(bin.components[k].key) {
                    continue;
                }
                let own = pixels(&bin.components[k].state, image).to_xywh().to_xyxy();
                if let Some(key) = inherited_key(&out.labelled, &bin.components, &own, config) {
                    bin.components[k].key = key;
                }
            }
        }
    }

    /// Forgets the tracks of keys no bin holds; returns the hits of those that were never
    /// reported (their boxes were, in hindsight, clutter: the online κ counts them).
    pub fn forget_unheld(&mut self, bins: &[Bin]) -> u32 {
        let mut phantom_hits = 0;
        self.tracks.retain(|m| {
            let held = bins
                .iter()
                .any(|b| b.components.iter().any(|c| c.key == m.key));
            if !held && m.id.is_none() {
                phantom_hits += m.hits;
            }
            held
        });
        phantom_hits
    }

    /// Whether `key`'s track has been reported (has an ID): a confirmed object.
    pub fn is_confirmed(&self, key: u64) -> bool {
        self.tracks.iter().any(|m| m.key == key && m.id.is_some())
    }
}

/// The key of the labelled track that a component of box `own` overlaps most (IoU ≥
/// `label_iou`), among those its bin does not hold already.
fn inherited_key(
    labelled: &[Labelled],
    bin: &[Component],
    own: &BoxXyxy,
    config: &ParticleConfig,
) -> Option<u64> {
    labelled
        .iter()
        .filter(|l| !bin.iter().any(|o| o.key == l.key))
        .map(|l| (iou(own, &l.bbox_px.to_xywh().to_xyxy()), l.key))
        .filter(|(o, _)| *o >= config.label_iou)
        .max_by(|a, b| a.0.total_cmp(&b.0).then(b.1.cmp(&a.1)))
        .map(|(_, key)| key)
}
