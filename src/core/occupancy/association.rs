//! Which cluster each predicted track explains: greedy, best IoU first.

use super::cluster::Cluster;
use super::motion::corners;
use super::state::TrackState;
use super::tracker::OccupancyConfig;
use crate::core::assignment::{greedy_matching, ScoredPair};
use crate::core::geometry::{iou, BoxXyxy};

/// The association of one frame.
#[derive(Clone, Debug, Default)]
pub(super) struct Association {
    /// Per track, the cluster it is scored on (its own or a shared one), if any.
    pub cluster_of: Vec<Option<usize>>,
    /// Per cluster, whether a track took it as its own.
    pub taken: Vec<bool>,
    /// Per cluster, how many tracks are scored on it.
    pub users: Vec<usize>,
}

impl Association {
    /// Greedy association, best IoU first; ties by track then cluster order. (All boxes here
    /// are at least a pixel wide and high: cluster bounds are whole pixels, track sizes are
    /// kept at 1 px or more, so [`iou`]'s tests for empty boxes never decide.)
    pub fn greedy(config: &OccupancyConfig, tracks: &[TrackState], clusters: &[Cluster]) -> Self {
        // (row, column) = (track, cluster), scored by IoU.
        let mut candidates: Vec<ScoredPair> = Vec::new();
        for (t, track) in tracks.iter().enumerate() {
            let predicted = corners(&track.mean);
            for (c, cluster) in clusters.iter().enumerate() {
                let bounds = BoxXyxy {
                    x1: f64::from(cluster.x1),
                    y1: f64::from(cluster.y1),
                    x2: f64::from(cluster.x2),
                    y2: f64::from(cluster.y2),
                };
                let overlap = iou(&predicted, &bounds);
                if overlap >= config.association_min_iou && overlap > 0.0 {
                    candidates.push(ScoredPair {
                        score: overlap,
                        row: t,
                        col: c,
                    });
                }
            }
        }
        let (mut cluster_of, mut taken) = (Vec::new(), Vec::new());
        greedy_matching(
            &mut candidates,
            tracks.len(),
            clusters.len(),
            &mut cluster_of,
            &mut taken,
        );
        // A track left without a cluster of its own whose prediction overlaps a taken one
        // shares it: objects that touch or occlude each other form one cluster, and each of
        // their tracks then explains its own part of it (the other part is far from its box and
        // scores as "no object", at no cost). Shared clusters do not guide the proposal.
        for c in &candidates {
            if cluster_of[c.row].is_none() {
                cluster_of[c.row] = Some(c.col);
            }
        }
        let mut users = vec![0usize; clusters.len()];
        for c in cluster_of.iter().flatten() {
            users[*c] += 1;
        }
        Association {
            cluster_of,
            taken,
            users,
        }
    }
}
