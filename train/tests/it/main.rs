//! The `train` crate's integration tests, one crate for the package (one test binary
//! instead of one per topic: burn's generic code is built and linked once). One module per
//! topic; `common` holds the helpers, among them the one lock on the device generator that
//! every test drawing from it holds (`common::device_lock`): the modules' tests share one
//! process now.

mod common;

mod correspondence;
mod data;
mod diffusion;
mod eval;
mod export;
mod frame;
mod mano;
mod normalise;
mod physics;
mod run;
mod sample;
mod stage1;
mod stage2;
mod torch_golden;
mod view;
