//! The `alignsim` command line. Errors are reported once, here, with their whole chain.

mod cli;

fn main() -> std::process::ExitCode {
    // Mesa's lavapipe rasterises on LP_NUM_THREADS threads (default: one per core). Its queue
    // thread and ours leave cores idle while they wait, so twice as many raster threads keep both
    // cores busy: about 1.3x the frames/s measured on the 2-core machine. An explicit setting
    // wins; GPUs ignore the variable.
    if std::env::var_os("LP_NUM_THREADS").is_none() {
        let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
        // SAFETY: nothing else runs yet; no other thread can read the environment concurrently.
        unsafe { std::env::set_var("LP_NUM_THREADS", (2 * cores).to_string()) };
    }
    match cli::run() {
        Ok(code) => code,
        Err(error) => {
            eprintln!("error: {error:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
