# Sourced by the scripts (from the repository root): what they share.

# build CARGO_ARGS...: brings the release binaries up to date (`cargo build --release --quiet`
# with these arguments). HEXAPOD_PREBUILT=1 says they already are and skips cargo: the docs
# test, which runs every command the docs name with --help, sets it.
build() {
  [ -n "${HEXAPOD_PREBUILT:-}" ] || cargo build --release --quiet "$@"
}
