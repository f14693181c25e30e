//! `manidext prep`: raw sequences → sharded Parquet. [`process`] runs the stages on one
//! sequence, [`sink`] writes the rolling shards, [`tables`] the side tables, and [`job`]
//! wires them together with the journal (resume) and the manifest; [`merge`] turns the
//! parts of a sharded prep into one output.

pub mod config;
pub mod job;
pub mod merge;
pub mod process;
pub mod sink;
pub mod tables;
