//! End-to-end tests: one binary, one module per stage.

mod annotate;
mod ingest;
mod sim;
mod sogm;
mod train;
mod util;
