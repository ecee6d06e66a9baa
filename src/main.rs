//! The `placemap` command. All logic lives in the library; see `cli`.

fn main() -> std::process::ExitCode {
    placemap::cli::main()
}
