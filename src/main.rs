//! The `placemap` command. All logic lives in the library; see `cli`.

fn main() -> std::process::ExitCode {
    // `placemap … | head` should end quietly when the reader goes away, as
    // Unix tools do, rather than panic on a broken pipe
    #[cfg(unix)]
    // SAFETY: restoring the default disposition of one signal at start-up,
    // before any thread exists.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    placemap::cli::main()
}
