//! The epoch plan and the worker threads that cut windows from decoded sequences and
//! hand out batches in order.

use pipeline::geometry::rng::SplitMix64;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::sync::{Arc, Mutex};

use super::decode::{Decoded, Values, decode_sequence};
use super::{PrepData, Result, bad};

/// A window of `length` frames of sequence `sequence` (index into `PrepData::sequences`)
/// from frame `start`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WindowRef {
    pub sequence: usize,
    pub start: usize,
}

/// A counter-based generator: SplitMix64 keyed by several words (each mixed in through one
/// generator step), so a draw depends on its keys only, never on what was drawn before.
pub fn counter_rng(words: &[u64]) -> SplitMix64 {
    let mut state = 0x6d61_6e69_6465_7874u64; // "manidext"
    for &w in words {
        state = SplitMix64::new(state ^ w).next_u64();
    }
    SplitMix64::new(state)
}

/// Uniform integer in `0..=max` (`max + 1` buckets of the 53-bit draw; bias < 2^-40 for the
/// sizes used here).
pub fn uniform(rng: &mut SplitMix64, max: usize) -> usize {
    ((rng.next_53() / (1u64 << 53) as f64) * (max + 1) as f64).floor().min(max as f64) as usize
}

/// The epoch's windows in training order: `per_sequence` windows of each sequence (`chosen`
/// indices, with their frame counts), starts uniform in `[0, max(0, n − length)]`, shuffled.
/// A pure function of its arguments.
pub fn epoch_plan(
    seed: u64,
    epoch: u64,
    chosen: &[usize],
    frames: impl Fn(usize) -> usize,
    per_sequence: usize,
    length: usize,
) -> Vec<WindowRef> {
    let mut plan = Vec::with_capacity(chosen.len() * per_sequence);
    for &sequence in chosen {
        let room = frames(sequence).saturating_sub(length);
        for k in 0..per_sequence {
            let mut rng = counter_rng(&[seed, epoch, sequence as u64, k as u64]);
            plan.push(WindowRef { sequence, start: uniform(&mut rng, room) });
        }
    }
    let mut rng = counter_rng(&[seed, epoch, u64::MAX]);
    for i in (1..plan.len()).rev() {
        plan.swap(i, uniform(&mut rng, i));
    }
    plan
}

/// One window as the step consumes it: every column `length` frames long, zero past the
/// sequence's end; `valid[l]` says whether frame l is real.
#[derive(Clone, Debug, PartialEq)]
pub struct Window {
    pub at: WindowRef,
    pub valid: Vec<bool>,
    pub columns: BTreeMap<String, (usize, Values)>,
}

/// A batch and its index in the epoch.
#[derive(Clone, Debug, PartialEq)]
pub struct Batch {
    pub index: usize,
    pub windows: Vec<Window>,
}

/// Byte-budgeted cache of decoded sequences (least recently used goes first).
struct Cache {
    budget: usize,
    bytes: usize,
    clock: u64,
    entries: HashMap<usize, (Arc<Decoded>, u64)>,
}

impl Cache {
    fn get(&mut self, sequence: usize) -> Option<Arc<Decoded>> {
        self.clock += 1;
        let clock = self.clock;
        self.entries.get_mut(&sequence).map(|(d, used)| {
            *used = clock;
            d.clone()
        })
    }

    fn put(&mut self, sequence: usize, decoded: Arc<Decoded>) {
        let size = decoded.bytes();
        if size > self.budget || self.entries.contains_key(&sequence) {
            return;
        }
        while self.bytes + size > self.budget {
            let Some((&oldest, _)) = self.entries.iter().min_by_key(|(_, (_, used))| *used) else { break };
            let (gone, _) = self.entries.remove(&oldest).expect("present");
            self.bytes -= gone.bytes();
        }
        self.clock += 1;
        self.bytes += size;
        self.entries.insert(sequence, (decoded, self.clock));
    }
}

/// Loader settings.
#[derive(Clone, Debug)]
pub struct LoaderOptions {
    /// Frames per window (L).
    pub length: usize,
    /// Reader threads (at least 1).
    pub workers: usize,
    /// Batches decoded ahead of the consumer.
    pub prefetch: usize,
    /// Bytes of decoded sequences kept between batches.
    pub cache_bytes: usize,
}

/// Batches of an epoch, in index order whatever the number of workers.
pub struct Loader {
    results: Receiver<(usize, Result<Batch>)>,
    tickets: SyncSender<()>,
    pending: BTreeMap<usize, Result<Batch>>,
    next: usize,
    total: usize,
    workers: Vec<std::thread::JoinHandle<()>>,
}

impl Loader {
    /// Starts the workers over `batches` (from [`epoch_plan`], cut by the caller) reading `columns`.
    pub fn new(
        data: Arc<PrepData>,
        columns: Vec<String>,
        batches: Vec<Vec<WindowRef>>,
        options: &LoaderOptions,
    ) -> Loader {
        let total = batches.len();
        let prefetch = options.prefetch.max(1);
        let (ticket_tx, ticket_rx) = sync_channel::<()>(prefetch);
        for _ in 0..prefetch {
            ticket_tx.send(()).expect("fresh channel");
        }
        let (result_tx, results) = sync_channel(prefetch);
        let queue = Arc::new(Mutex::new((0usize, ticket_rx)));
        let batches = Arc::new(batches);
        let cache =
            Arc::new(Mutex::new(Cache { budget: options.cache_bytes, bytes: 0, clock: 0, entries: HashMap::new() }));
        let workers = (0..options.workers.max(1))
            .map(|_| {
                let (queue, batches, cache, data, columns, tx) =
                    (queue.clone(), batches.clone(), cache.clone(), data.clone(), columns.clone(), result_tx.clone());
                let length = options.length;
                std::thread::spawn(move || {
                    loop {
                        // take a ticket and the next batch index together
                        let index = {
                            let mut q = queue.lock().expect("queue");
                            if q.0 >= batches.len() || q.1.recv().is_err() {
                                return;
                            }
                            q.0 += 1;
                            q.0 - 1
                        };
                        let batch = assemble(&data, &columns, &batches[index], length, &cache)
                            .map(|windows| Batch { index, windows });
                        if tx.send((index, batch)).is_err() {
                            return;
                        }
                    }
                })
            })
            .collect();
        Loader { results, tickets: ticket_tx, pending: BTreeMap::new(), next: 0, total, workers }
    }
}

fn assemble(
    data: &PrepData,
    columns: &[String],
    refs: &[WindowRef],
    length: usize,
    cache: &Mutex<Cache>,
) -> Result<Vec<Window>> {
    let names: Vec<&str> = columns.iter().map(String::as_str).collect();
    refs.iter()
        .map(|&at| {
            let cached = cache.lock().expect("cache").get(at.sequence);
            let decoded = match cached {
                Some(d) => d,
                None => {
                    let d = Arc::new(decode_sequence(&data.sequences[at.sequence], &names)?);
                    cache.lock().expect("cache").put(at.sequence, d.clone());
                    d
                }
            };
            let valid_frames = decoded.frames.saturating_sub(at.start).min(length);
            let columns = decoded
                .columns
                .iter()
                .map(|(name, (width, values))| {
                    (name.clone(), (*width, values.window(*width, at.start, valid_frames, length)))
                })
                .collect();
            Ok(Window { at, valid: (0..length).map(|l| l < valid_frames).collect(), columns })
        })
        .collect()
}

impl Iterator for Loader {
    type Item = Result<Batch>;

    fn next(&mut self) -> Option<Result<Batch>> {
        if self.next >= self.total {
            return None;
        }
        while !self.pending.contains_key(&self.next) {
            match self.results.recv() {
                Ok((index, batch)) => {
                    self.pending.insert(index, batch);
                }
                Err(_) => return Some(Err(bad(Path::new("loader"), "the reader threads stopped"))),
            }
        }
        let batch = self.pending.remove(&self.next).expect("present");
        self.next += 1;
        let _ = self.tickets.send(());
        Some(batch)
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        // unblock the workers: no more tickets, no more receiver
        let (dead_tx, _) = sync_channel(1);
        drop(std::mem::replace(&mut self.tickets, dead_tx));
        let (_, dead_rx) = sync_channel(1);
        drop(std::mem::replace(&mut self.results, dead_rx));
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}
