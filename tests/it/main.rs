//! The `manidext` binary's integration tests, one crate for the package (each test file
//! once was a crate of its own, compiled and linked apart; together they cost about 30 s of
//! a cold build and 15 s of an edit in `train/src`). One module per topic; `common` holds
//! the helpers.

mod common;

mod cli;
mod configs;
mod contract;
mod object_store;
mod prep;
mod real_arctic;
mod sql;
mod train;
mod verify;
