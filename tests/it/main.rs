//! End-to-end tests: one binary, one module per stage.

mod annotate;
mod engine;
mod eval;
mod export;
mod ingest;
mod layout;
mod maintain;
mod pipeline;
mod risk;
mod serve;
mod sim;
mod sogm;
mod store;
mod train;
mod util;
