//! End-to-end tests: one binary, one module per stage.

mod annotate;
mod ingest;
mod pipeline;
mod risk;
mod sim;
mod sogm;
mod train;
mod util;
