//! Benchmarks that run as library code, printed by `sogm bench ...` (the others still live
//! beside their commands in `src/cli/`).

pub mod scale;
