//! Log set-up shared by every binary: `tracing` to stderr, filtered by `RUST_LOG` (default `info`).

pub fn init() {
    init_with("info");
}

/// The same with another default filter (the bridge keeps Zenoh's own logs to warnings).
pub fn init_with(default: &str) {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| default.into()),
        )
        .with_writer(std::io::stderr)
        .init();
}

/// `println!` for progress output that nobody has to read: a closed stdout (`launch | head -1`)
/// drops the line instead of panicking the process and failing the run.
#[macro_export]
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout(), $($arg)*);
    }};
}
