//! The `pipeline` crate's integration tests, one crate for the package (one test binary
//! instead of one per topic: generic code is built and linked once). One module per
//! topic; `common` holds the helpers; the files they read are in `tests/fixtures/`.

mod common;

mod bad_input;
mod canon;
mod correspondence;
mod embedding;
mod formats;
mod geodesic;
mod hand;
mod real_arctic;
mod sample;
mod sources;
mod stages;
mod synthetic_motion;
