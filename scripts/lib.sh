# Sourced by the scripts (from the repository root): what they share.

# build CARGO_ARGS...: brings the release binaries up to date (`cargo build --release --quiet`
# with these arguments). HEXAPOD_PREBUILT=1 says they already are and skips cargo: the docs
# test, which runs every command the docs name with --help, sets it.
build() {
  [ -n "${HEXAPOD_PREBUILT:-}" ] || cargo build --release --quiet "$@"
}

# robot_world RUN_DIR FILE: FILE, a [hardware] table for --eval-with, gets what a trained walk
# meets on the robot: an IMU at id 200 if the walk acts on one (then `imu` holds the emulator's
# `--imu 200`, else it is empty), and the robot's own world, none of the training's simulated
# delays, ground or faults.
robot_world() {
  imu=()
  if grep -q '^imu = true' "$1/config.toml"; then
    imu=(--imu 200); echo "imu_id = 200" >> "$2"
  fi
  printf '[latency]\n[terrain]\n[faults]\n[perturbation]\n' >> "$2"
}
