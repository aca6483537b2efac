//! The flags the launcher gives every process of a run (sim-server, leg-agent, coordinator,
//! recorder, bridge): one definition, flattened into each binary's command line.

use std::path::PathBuf;

/// `--instance NAME --config FILE --run-dir DIR`.
#[derive(clap::Args, Clone, Debug, PartialEq)]
pub struct ProcessArgs {
    /// Instance name: the bus services live under `hexapod/<instance>/`.
    #[arg(long)]
    pub instance: String,
    /// Run configuration (TOML), as resolved by the launcher (`RUN_DIR/config.toml`).
    #[arg(long)]
    pub config: PathBuf,
    /// Run directory: where the process writes its share of the run's files (its
    /// `latency-*.json`, logs, policies).
    #[arg(long)]
    pub run_dir: PathBuf,
}

impl ProcessArgs {
    /// The command-line arguments that parse back into these (what the launcher passes on).
    pub fn to_args(&self) -> Vec<String> {
        vec![
            "--instance".into(),
            self.instance.clone(),
            "--config".into(),
            self.config.display().to_string(),
            "--run-dir".into(),
            self.run_dir.display().to_string(),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[arg(long)]
        leg: String,
        #[command(flatten)]
        process: ProcessArgs,
    }

    #[test]
    fn the_three_flags_parse_beside_a_binary_s_own_and_each_is_required() {
        let cli = Cli::try_parse_from([
            "leg-agent",
            "--leg",
            "L2",
            "--instance",
            "walk-1",
            "--config",
            "r/config.toml",
            "--run-dir",
            "r",
        ])
        .unwrap();
        assert_eq!(cli.leg, "L2");
        assert_eq!(
            cli.process,
            ProcessArgs {
                instance: "walk-1".into(),
                config: "r/config.toml".into(),
                run_dir: "r".into(),
            }
        );
        // What the launcher passes on parses back into the same.
        let args = [
            vec!["leg-agent".to_string(), "--leg".into(), "L2".into()],
            cli.process.to_args(),
        ];
        assert_eq!(
            Cli::try_parse_from(args.concat()).unwrap().process,
            cli.process
        );
        for missing in ["--instance", "--config", "--run-dir"] {
            let mut args = vec![
                "leg-agent",
                "--leg",
                "L2",
                "--instance",
                "i",
                "--config",
                "c",
                "--run-dir",
                "d",
            ];
            let at = args.iter().position(|a| *a == missing).unwrap();
            args.drain(at..at + 2);
            let err = Cli::try_parse_from(args).err().expect("refused");
            assert!(err.to_string().contains(missing), "{err}");
        }
    }
}
