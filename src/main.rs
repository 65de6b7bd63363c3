//! The `sogm` command line. All logic lives in the library; this maps outcomes to exit codes:
//! 0 ok, 1 error, 2 usage, 3 finished with data loss.

fn main() -> std::process::ExitCode {
    sogm::cli::main()
}
