//! The `manidext` binary's integration tests, one crate for the package (each test file
//! once was a crate of its own, and each such crate built and linked burn's, arrow's and
//! DataFusion's generic code again). One module per topic; `common` holds the helpers.

mod common;

mod cli;
mod configs;
mod contract;
mod object_store;
mod prep;
mod sql;
mod train;
