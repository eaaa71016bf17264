//! Per-(ground-truth id, tracker id) accumulators, stored only for pairs that ever overlap.
//!
//! A tracker that emits a new id per box (detections scored as one-frame tracks) has thousands
//! of ids per sequence; dense `gt × tracker` tables would then cost hundreds of megabytes.

use std::collections::HashMap;

/// Values of type `T` keyed by (gt id, tracker id), created on first touch.
#[derive(Debug)]
pub struct PairTable<T> {
    index: HashMap<(usize, usize), usize>,
    entries: Vec<((usize, usize), T)>,
}

impl<T: Default> PairTable<T> {
    pub fn new() -> Self {
        PairTable {
            index: HashMap::new(),
            entries: Vec::new(),
        }
    }

    pub fn entry(&mut self, gt: usize, tracker: usize) -> &mut T {
        let next = self.entries.len();
        let slot = *self.index.entry((gt, tracker)).or_insert(next);
        if slot == next {
            self.entries.push(((gt, tracker), T::default()));
        }
        &mut self.entries[slot].1
    }

    pub fn get(&self, gt: usize, tracker: usize) -> Option<&T> {
        self.index.get(&(gt, tracker)).map(|&i| &self.entries[i].1)
    }

    /// All pairs in ascending (gt, tracker) order, so sums over them do not depend on hashing.
    pub fn into_sorted(mut self) -> Vec<((usize, usize), T)> {
        self.entries.sort_unstable_by_key(|(key, _)| *key);
        self.entries
    }
}
