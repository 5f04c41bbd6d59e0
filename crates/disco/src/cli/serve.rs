//! `disco serve`'s flags, made into a [`ServePolicySpec`].

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Result;
use disco_nn::WeightPrecision;
use disco_sim::Task;

use super::guide::GuideArgs;
use crate::deploy::Target;
use crate::serve::{Batching, ServePolicySpec, ServeSpec, TlsFiles};

/// Arguments of `disco serve`.
#[derive(Clone, Debug, clap::Args)]
pub struct ServeArgs {
    /// Policy run directory (its newest checkpoint), a checkpoint sidecar `step-N.json`, or a
    /// LeRobot state DiffusionPolicy directory.
    #[arg(long)]
    pub policy: PathBuf,
    /// The task a task-conditioned policy is told, and DynaGuide steers towards (on the
    /// playtable with its presets; with --state-dim, the goal examples' label).
    #[arg(long)]
    pub task: Option<String>,
    /// Serve another environment's frame: `observation.state` is its first N values, the rest
    /// `observation.environment_state` (default: the playtable's frame).
    #[arg(long)]
    pub state_dim: Option<usize>,
    /// Actions executed per chunk (default: the policy's n_action_steps; with --guide 14, the
    /// reference's guided path).
    #[arg(long)]
    pub executed_steps: Option<usize>,
    /// How the policy stores its convolution kernels while it samples: `f32` (as trained) or
    /// `bf16` (half the bytes a batch-1 chunk reads; the arithmetic stays f32).
    #[arg(long, default_value_t = WeightPrecision::F32)]
    pub weights: WeightPrecision,
    /// Address to listen on; loopback unless another interface is named (0.0.0.0 for all).
    #[arg(long, default_value_t = ServeSpec::default().addr)]
    pub addr: SocketAddr,
    /// How long the policy worker waits for more requests after the first before drawing a
    /// batch, in milliseconds (0: draw what is waiting at once).
    #[arg(long, default_value_t = Batching::default().window.as_secs_f64() * 1e3)]
    pub batch_window_ms: f64,
    /// Rows of one batched policy call at most.
    #[arg(long, default_value_t = Batching::default().max_batch)]
    pub max_batch: usize,
    /// Chunk requests waiting at most; one more is answered RESOURCE_EXHAUSTED.
    #[arg(long, default_value_t = Batching::default().queue)]
    pub queue: usize,
    /// The largest request or reply, in bytes.
    #[arg(long, default_value_t = ServeSpec::default().max_message_bytes)]
    pub max_message_bytes: usize,
    /// Episodes open at once at most (one idle for 10 minutes makes room for a new one).
    #[arg(long, default_value_t = ServeSpec::default().max_episodes)]
    pub max_episodes: usize,
    /// A file holding the bearer token every policy call and metrics scrape must carry
    /// (`authorization: Bearer <token>`); keep it mode 600.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Serve TLS with this PEM certificate chain (with --tls-key).
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// The PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// DynaGuide steering (none by default).
    #[command(flatten)]
    pub guide: GuideArgs,
}

impl ServeArgs {
    /// The server these flags ask for, a bad value named by its flag.
    pub fn spec(&self) -> Result<ServePolicySpec> {
        if !(self.batch_window_ms.is_finite() && (0.0..=1000.0).contains(&self.batch_window_ms)) {
            anyhow::bail!(
                "--batch-window-ms {} must be between 0 and 1000",
                self.batch_window_ms
            );
        }
        let target = match self.state_dim {
            None => Target::Playtable(
                self.task
                    .as_deref()
                    .map(|t| {
                        t.parse::<Task>()
                            .map_err(|e| anyhow::anyhow!("--task: {e}"))
                    })
                    .transpose()?,
            ),
            Some(n) => Target::Other {
                task: self.task.clone(),
                proprio_dim: Some(n),
            },
        };
        let steering = self.guide.steering()?;
        if self.guide.guide.is_some() && self.task.is_none() {
            anyhow::bail!("--guide steers towards a task: give --task");
        }
        let serve = ServeSpec {
            addr: self.addr,
            batching: Batching {
                window: Duration::from_secs_f64(self.batch_window_ms / 1e3),
                max_batch: self.max_batch,
                queue: self.queue,
            },
            max_message_bytes: self.max_message_bytes,
            max_episodes: self.max_episodes,
            token_file: self.token_file.clone(),
            tls: self
                .tls_cert
                .clone()
                .zip(self.tls_key.clone())
                .map(|(cert, key)| TlsFiles { cert, key }),
            ..ServeSpec::default()
        };
        serve.check()?;
        Ok(ServePolicySpec {
            policy: self.policy.clone(),
            target,
            steering,
            executed_steps: self.executed_steps,
            weights: self.weights,
            serve,
        })
    }
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        args: ServeArgs,
    }

    #[test]
    fn the_flags_defaults_are_the_specs() {
        let spec = Cli::parse_from(["serve", "--policy", "p"])
            .args
            .spec()
            .unwrap();
        assert_eq!(spec.serve, ServeSpec::default());
        assert!(spec.serve.addr.ip().is_loopback());
    }

    #[test]
    fn bad_values_are_named_by_their_flag() {
        let err = |argv: &[&str]| {
            let argv = [&["serve", "--policy", "p"][..], argv].concat();
            Cli::parse_from(argv).args.spec().err().unwrap().to_string()
        };
        assert!(err(&["--max-batch", "0"]).contains("--max-batch"));
        assert!(err(&["--batch-window-ms", "2000"]).contains("--batch-window-ms"));
        assert!(err(&["--task", "fly"]).starts_with("--task"));
    }
}
