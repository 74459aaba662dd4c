//! `awet status --learner URL [--token-file F] [--tls-ca CA [--tls-cert C --tls-key K]] [--json]`.

use std::time::Duration;

use anyhow::Context;
use awet_common::protocol::Status;
use awet_proto::v1::learner_client::LearnerClient;
use awet_proto::v1::StatusRequest;

use crate::args::StatusArgs;
use crate::{usage, Failure};

pub fn status(a: StatusArgs) -> Result<(), Failure> {
    let files = awet_proto::tls::ClientFiles { ca: a.tls_ca.clone(), cert: a.tls_cert.clone(), key: a.tls_key.clone() };
    let tls = files.config(&a.learner).map_err(|e| usage(anyhow::anyhow!(e)))?;
    let endpoint = awet_proto::tls::endpoint(&a.learner, tls.as_ref())
        .map_err(|e| usage(anyhow::anyhow!("--learner: {e}")))?
        .connect_timeout(Duration::from_secs(3))
        .timeout(Duration::from_secs(10));
    let token = awet_proto::auth::read_token(a.token_file.as_deref()).map_err(|e| usage(anyhow::anyhow!(e)))?;
    let auth = awet_proto::auth::Bearer::new(token.as_deref()).map_err(|e| usage(anyhow::anyhow!(e)))?;
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let s = rt
        .block_on(async {
            let channel = endpoint.connect().await?;
            let reply = LearnerClient::with_interceptor(channel, auth).status(StatusRequest {}).await?;
            Ok::<_, anyhow::Error>(reply.into_inner())
        })
        .with_context(|| format!("asking {} for its status", a.learner))?;
    let s = Status::try_from(s).with_context(|| format!("the status reply of {}", a.learner))?;
    if a.json {
        println!("{}", serde_json::to_string(&s)?);
        return Ok(());
    }
    println!("phase               {} ({})", s.phase, s.task);
    println!("episodes kept       {} / {} ({} steps)", s.episodes_kept, s.episode_budget, s.steps_kept);
    println!("episodes discarded  {} (by the actors' ET check)", s.episodes_discarded);
    println!("updates             {} ({:.1} per second)", s.updates, s.updates_per_second);
    println!("policy version      {} (max lag {})", s.policy_version, s.max_lag);
    if let Some(success) = s.last_eval_success {
        println!("last evaluation     {:.0}% at {} episodes", 100.0 * success, s.last_eval_episodes);
    }
    println!("A_A, mean Q         {:.3}, agent {:.3}, expert {:.3}", s.a_a, s.q_agent, s.q_expert);
    println!("buffers             D_A {}, D_E {}", s.agent_buffer, s.expert_buffer);
    println!("rejected rollouts   {} (and {} abandoned by their senders)", s.rejected, s.abandoned);
    if s.skipped_updates > 0 {
        println!("skipped updates     {} (a non-finite loss: nothing changed)", s.skipped_updates);
    }
    if s.withheld_policies > 0 {
        println!("withheld policies   {} (a non-finite weight: not broadcast)", s.withheld_policies);
    }
    if s.replayed > 0 {
        println!("replayed rollouts   {} ({} not as sent; {:.1} ms each)", s.replayed, s.replay_mismatches, 1e3 * s.replay_seconds);
    }
    if s.idle_seconds >= 10.0 {
        println!("idle                no actor has sent anything for {:.0} s", s.idle_seconds);
    }
    println!("wall time           {:.0} s", s.wall_seconds);
    println!("{:>5} {:>9} {:>8} {:>10} {:>9} {:>9} {:>5} {:>10}", "actor", "transport", "kept", "discarded", "rejected", "replayed", "lag", "last seen");
    for r in &s.actors {
        let cut = if r.banned { "  cut off: its replays differed" } else { "" };
        let replayed = format!("{}/{}", r.replayed, r.replayed + r.replay_mismatches);
        println!("{:>5} {:>9} {:>8} {:>10} {:>9} {:>9} {:>5} {:>9.1}s{cut}", r.id, r.transport.name(), r.kept, r.discarded, r.rejected, replayed, r.lag, r.last_seen_seconds);
    }
    Ok(())
}
