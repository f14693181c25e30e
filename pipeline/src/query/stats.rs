//! `manidext stats`: the report's queries and their answers.

use super::{Dataset, QueryError};
use arrow_array::RecordBatch;

/// One query of `manidext stats`: a name, what it answers, and its SQL.
#[derive(Clone, Debug)]
pub struct StatQuery {
    pub name: &'static str,
    pub title: &'static str,
    pub sql: &'static str,
    /// The table it reads (the query is left out when the output has none).
    pub table: &'static str,
}

/// The report's queries, in order. Each is plain SQL over the registered tables, so users
/// can copy and adapt it (`manidext stats --show-sql`).
pub const STATS: &[StatQuery] = &[
    StatQuery {
        name: "counts",
        title: "sequences and frames per dataset, split and object",
        sql: "SELECT dataset, split, object, COUNT(*) AS sequences, SUM(frames) AS frames\n\
              FROM sequences\n\
              GROUP BY dataset, split, object\n\
              ORDER BY dataset, split, object",
        table: "sequences",
    },
    StatQuery {
        name: "clip_lengths",
        title: "clip lengths (kept frames per sequence)",
        sql: "SELECT dataset, COUNT(*) AS sequences,\n\
              \x20      MIN(frames) AS min_frames,\n\
              \x20      median(CAST(frames AS DOUBLE)) AS median_frames,\n\
              \x20      MAX(frames) AS max_frames,\n\
              \x20      MIN(frames / fps) AS min_seconds, MAX(frames / fps) AS max_seconds\n\
              FROM sequences\n\
              GROUP BY dataset\n\
              ORDER BY dataset",
        table: "sequences",
    },
    StatQuery {
        name: "contact_share",
        title: "share of frames in contact, per hand (frames where the hand exists)",
        sql: "SELECT dataset, split, COUNT(*) AS frames,\n\
              \x20      SUM(CASE WHEN list_at(in_contact, 0) THEN 1 ELSE 0 END) * 1.0\n\
              \x20        / NULLIF(SUM(CASE WHEN list_at(hand_present, 0) THEN 1 ELSE 0 END), 0) AS left_share,\n\
              \x20      SUM(CASE WHEN list_at(in_contact, 1) THEN 1 ELSE 0 END) * 1.0\n\
              \x20        / NULLIF(SUM(CASE WHEN list_at(hand_present, 1) THEN 1 ELSE 0 END), 0) AS right_share\n\
              FROM frames\n\
              GROUP BY dataset, split\n\
              ORDER BY dataset, split",
        table: "frames",
    },
    StatQuery {
        name: "contact_distance",
        title: "hand-object distance per frame (min_distance, metres): percentiles per hand",
        sql: "SELECT dataset, hand, COUNT(*) AS frames,\n\
              \x20      percentile_cont(0.1) WITHIN GROUP (ORDER BY d) AS p10,\n\
              \x20      percentile_cont(0.5) WITHIN GROUP (ORDER BY d) AS p50,\n\
              \x20      percentile_cont(0.9) WITHIN GROUP (ORDER BY d) AS p90,\n\
              \x20      MAX(d) AS max\n\
              FROM (SELECT dataset, 'left' AS hand, list_at(min_distance, 0) AS d FROM frames\n\
              \x20     WHERE list_at(hand_present, 0)\n\
              \x20     UNION ALL\n\
              \x20     SELECT dataset, 'right' AS hand, list_at(min_distance, 1) AS d FROM frames\n\
              \x20     WHERE list_at(hand_present, 1))\n\
              GROUP BY dataset, hand\n\
              ORDER BY dataset, hand",
        table: "frames",
    },
    StatQuery {
        name: "label_agreement",
        title: "agreement of the dataset's own contact labels with the geometric contact",
        sql: "SELECT dataset, COUNT(*) AS sequences, AVG(contact_agreement) AS mean_agreement,\n\
              \x20      MIN(contact_agreement) AS min_agreement\n\
              FROM sequences\n\
              WHERE contact_agreement IS NOT NULL\n\
              GROUP BY dataset\n\
              ORDER BY dataset",
        table: "sequences",
    },
    StatQuery {
        name: "skipped",
        title: "skipped sequences and why",
        sql: "SELECT sequence_id, reason FROM skipped ORDER BY sequence_id",
        table: "skipped",
    },
];

/// One answered query of the report.
pub struct StatResult {
    pub query: &'static StatQuery,
    pub batches: Vec<RecordBatch>,
    pub seconds: f64,
}

impl Dataset {
    /// Runs every report query (a query whose table is absent, say `frames` of an output
    /// without kept frames, is skipped).
    pub fn stats(&self) -> Result<Vec<StatResult>, QueryError> {
        self.stats_repeated(1)
    }

    /// [`stats`](Self::stats) with each query run `repeat` times; `seconds` is the best
    /// (for benchmarks: later runs find the file metadata cached).
    pub fn stats_repeated(&self, repeat: usize) -> Result<Vec<StatResult>, QueryError> {
        let tables = self.table_names();
        let mut out = Vec::new();
        for q in STATS {
            if !tables.iter().any(|t| t == q.table) {
                continue;
            }
            let mut best = f64::INFINITY;
            let mut batches = Vec::new();
            for _ in 0..repeat.max(1) {
                let started = std::time::Instant::now();
                batches = self.sql(q.sql)?;
                best = best.min(started.elapsed().as_secs_f64());
            }
            out.push(StatResult { query: q, batches, seconds: best });
        }
        Ok(out)
    }
}
