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
    // Mesa's device-select Vulkan layer connects to a Wayland display when the instance enables
    // Wayland surfaces (wgpu's does) to find the display's GPU; headless, that prints
    // "error: XDG_RUNTIME_DIR is invalid" once per renderer. wgpu ranks the adapters itself (we
    // ask for high performance), so the layer is off without a display unless the user asks
    // for it (MESA_VK_DEVICE_SELECT).
    if [
        "WAYLAND_DISPLAY",
        "DISPLAY",
        "NODEVICE_SELECT",
        "MESA_VK_DEVICE_SELECT",
    ]
    .iter()
    .all(|v| std::env::var_os(v).is_none())
    {
        // SAFETY: as above.
        unsafe { std::env::set_var("NODEVICE_SELECT", "1") };
    }
    // candle runs large element-wise ops on its own pool of spinning workers, beside rayon's,
    // which runs our kernels and the GEMMs. On a few cores the two pools take turns at the same
    // cores (each spins while the other works): one candle thread, the calling one, made a
    // training step of the LSTM head 1.3x faster on the 2-core machine and changed neither
    // the Perceiver's nor the backbone's. An explicit setting wins.
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: as above.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
    match cli::run() {
        Ok(code) => code,
        Err(error) => {
            eprintln!("error: {error:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
