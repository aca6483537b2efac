//! `sim-server`: the hexapod physics. `serve` runs it on the bus, `check-model` validates a
//! URDF, `bench` measures the step.

mod bench_round;
mod serve;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use shared::process_args::ProcessArgs;
use shared::{JointKind, SimConfig};
use sim_server::{RobotModel, Simulation, bench};
use std::path::PathBuf;

/// Counted, so that `bench` can report the allocations of a physics step.
#[global_allocator]
static ALLOCATOR: sim_server::alloc_count::Counting = sim_server::alloc_count::Counting;

#[derive(Parser)]
#[command(
    name = "sim-server",
    version,
    about = "rapier3d physics of the PhantomX hexapod"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Serve the physics on the iceoryx2 bus of an instance (started by `scripts/launch`).
    Serve(ProcessArgs),
    /// Load a robot URDF, check it, and print its links, masses and joints.
    /// Exits non-zero with the file and element named if the model is unusable.
    CheckModel {
        /// URDF file to check (default: the built-in PhantomX model).
        #[arg(long)]
        model: Option<PathBuf>,
    },
    /// Measure the 1 → 6 → 1 message round of a control step between real processes, over
    /// iceoryx2 with each wait strategy and over Unix domain sockets as the baseline.
    BenchRound {
        /// Measured rounds per setting.
        #[arg(long, default_value_t = 20000)]
        rounds: u64,
        /// Rounds run before measuring.
        #[arg(long, default_value_t = 500)]
        warmup: u64,
        /// Spin budget of `spin-then-block` and `yield`, µs.
        #[arg(long, default_value_t = 50)]
        spin_us: u64,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// One of the six answering processes of `bench-round` (started by it).
    #[command(hide = true)]
    BenchRoundPeer {
        #[arg(long)]
        leg: shared::Leg,
        #[arg(long)]
        instance: Option<String>,
        #[arg(long, default_value = "block")]
        wait: String,
        #[arg(long, default_value_t = 0)]
        spin_us: u64,
        #[arg(long)]
        socket: Option<PathBuf>,
    },
    /// Measure the physics step: standing under PD torques and under random torques.
    Bench(BenchArgs),
}

#[derive(clap::Args)]
struct BenchArgs {
    /// URDF file (default: the built-in PhantomX model).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Physics time step, s.
    #[arg(long, default_value_t = 1e-3)]
    dt: f64,
    /// Solver substeps per physics step (default: the simulator's default).
    #[arg(long)]
    solver_iterations: Option<usize>,
    /// Gauss-Seidel passes per substep (default: the simulator's default).
    #[arg(long)]
    pgs_iterations: Option<usize>,
    /// Unbiased relaxation passes per substep (default: the simulator's default).
    #[arg(long)]
    stabilization_iterations: Option<usize>,
    /// Let every link with a collision shape touch the ground, not only torso and feet.
    #[arg(long)]
    all_link_contacts: bool,
    /// Physics steps per repetition.
    #[arg(long, default_value_t = 5000)]
    steps: usize,
    /// Repetitions per scenario; the median is reported.
    #[arg(long, default_value_t = 7)]
    repetitions: usize,
    /// Seed of the random torques.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    /// Measure every lever of the step's cost instead (time step, substeps, Gauss-Seidel
    /// passes, stabilization, contacts: `sim_server::bench::LEVERS`), each with the fidelity
    /// targets it misses; the other settings are the base they change.
    #[arg(long)]
    levers: bool,
}

fn main() -> Result<()> {
    shared::logging::init();
    match Cli::parse().command {
        Command::Serve(process) => {
            let config = shared::RunConfig::load(&process.config)?;
            serve::serve(&process.instance, &config, &process.run_dir)
        }
        Command::CheckModel { model } => check_model(model),
        Command::BenchRound {
            rounds,
            warmup,
            spin_us,
            json,
        } => bench_round(rounds, warmup, spin_us, json),
        Command::BenchRoundPeer {
            leg,
            instance,
            wait,
            spin_us,
            socket,
        } => match (socket, instance) {
            (Some(path), _) => bench_round::socket_peer(&path),
            (None, Some(instance)) => {
                let wait = match wait.as_str() {
                    "spin-then-block" => shared::run_config::WaitStrategy::SpinThenBlock,
                    "yield" => shared::run_config::WaitStrategy::Yield,
                    _ => shared::run_config::WaitStrategy::Block,
                };
                bench_round::iceoryx2_peer(&instance, leg, wait, spin_us)
            }
            (None, None) => anyhow::bail!("bench-round-peer needs --socket or --instance"),
        },
        Command::Bench(args) => bench(args),
    }
}

fn bench_round(rounds: u64, warmup: u64, spin_us: u64, json: bool) -> Result<()> {
    anyhow::ensure!(rounds > 0, "--rounds must be positive");
    use shared::run_config::WaitStrategy;
    let mut results = Vec::new();
    for wait in [
        WaitStrategy::Block,
        WaitStrategy::SpinThenBlock,
        WaitStrategy::Yield,
    ] {
        results.push(bench_round::iceoryx2_rounds(wait, spin_us, rounds, warmup)?);
    }
    results.push(bench_round::socket_rounds(rounds, warmup)?);
    if json {
        println!(
            "{}",
            serde_json::json!({ "rounds": rounds, "results": results })
        );
    } else {
        print!("{}", bench_round::table(&results, rounds));
    }
    Ok(())
}

fn bench(a: BenchArgs) -> Result<()> {
    let mut config = SimConfig {
        dt: a.dt,
        control_hz: 1.0 / (a.dt * (1.0 / (50.0 * a.dt)).round()),
        ..SimConfig::default()
    };
    if let Some(n) = a.solver_iterations {
        config.solver_iterations = n;
    }
    if let Some(n) = a.pgs_iterations {
        config.pgs_iterations = n;
    }
    if let Some(n) = a.stabilization_iterations {
        config.stabilization_iterations = n;
    }
    if a.all_link_contacts {
        config.contact = shared::Contact::AllLinks;
    }
    config.validate("").context("invalid benchmark settings")?;
    anyhow::ensure!(
        a.steps > 0 && a.repetitions > 0,
        "--steps and --repetitions must be positive"
    );
    let model = RobotModel::load(a.model.as_deref())?;
    if a.levers {
        let results = bench::levers(&config, &model, a.steps, a.repetitions, a.seed);
        if a.json {
            println!("{}", serde_json::to_string(&results)?);
        } else {
            print!("{}", bench::levers_table(&results));
        }
        return Ok(());
    }
    let report = bench::run(&config, &model, a.steps, a.repetitions, a.seed);
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print!("{}", report.table());
    }
    Ok(())
}

fn check_model(path: Option<PathBuf>) -> Result<()> {
    let model = RobotModel::load(path.as_deref())?;
    println!("model `{}` from {}", model.name, model.source);
    println!(
        "{:<16} {:>9} {:>11} {:>11} {:>11}  shapes",
        "link", "mass (kg)", "Ixx", "Iyy", "Izz"
    );
    let mut mismatched = Vec::new();
    for link in &model.links {
        let i = link.inertia;
        println!(
            "{:<16} {:>9.4} {:>11.3e} {:>11.3e} {:>11.3e}  {}",
            link.name,
            link.mass,
            i[0][0],
            i[1][1],
            i[2][2],
            link.collisions.len()
        );
        if let Some(shape) = RobotModel::shape_inertia(link) {
            let urdf = [i[0][0], i[1][1], i[2][2]];
            if shape
                .to_array()
                .iter()
                .zip(urdf)
                .any(|(s, u)| (s - u).abs() > 0.02 * u)
            {
                mismatched.push(link.name.clone());
            }
        }
    }
    println!("total mass {:.4} kg", model.total_mass());
    println!();
    println!(
        "{:<10} {:<16} {:<16} {:>9} {:>9} {:>8} {:>8}",
        "joint", "parent", "child", "lower°", "upper°", "effort", "vel"
    );
    for j in &model.joints {
        println!(
            "{:<10} {:<16} {:<16} {:>9.1} {:>9.1} {:>8.2} {:>8.2}",
            j.name,
            model.links[j.parent].name,
            model.links[j.child].name,
            j.lower.to_degrees(),
            j.upper.to_degrees(),
            j.effort,
            j.velocity
        );
    }
    let standing = Simulation::standing_height(&model);
    println!();
    println!(
        "standing torso height {standing:.4} m; joint kinds per leg: {:?}",
        JointKind::ALL.map(JointKind::name)
    );
    if !mismatched.is_empty() {
        tracing::warn!(links = ?mismatched, "URDF inertia differs by more than 2% from the one its collision shape and mass imply");
    }
    Ok(())
}
