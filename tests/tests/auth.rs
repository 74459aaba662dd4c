//! The learner's bearer token, with real processes: a learner started with a token refuses
//! every call of the `Learner` service without it or with another one (`UNAUTHENTICATED`:
//! register, submit, the weights, status), keeps health open, and trains with an actor and
//! `awet status` that carry it; a learner told to listen on a non-loopback address without a
//! token refuses to start.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use awet_proto::v1 as pb;
use awet_proto::v1::learner_client::LearnerClient;
use awet_tests::procs::{bin, read_json, wait_for_address, Proc};
use awet_tests::repo_root;

const TOKEN: &str = "test-token-0123456789abcdef";

fn learner_cmd(run_dir: &Path, listen: &str, extra: &[&str]) -> Command {
    let root = repo_root();
    let mut cmd = Command::new(bin("learner"));
    cmd.current_dir(&root).arg("--config").arg(root.join("deploy/configs/pendulum.toml")).arg("--run-dir").arg(run_dir).arg("--listen").arg(listen);
    for s in ["actors.local=0", "online.episodes=3", "offline.critic_steps=10", "offline.actor_steps=10", "eval.episodes=2", "eval.every=1000"] {
        cmd.arg("--set").arg(s);
    }
    cmd.arg("--set").arg(format!("demos.path=\"{}\"", run_dir.with_extension("npz").display()));
    cmd.args(extra);
    cmd
}

#[test]
fn without_the_token_every_call_is_refused_and_with_it_the_run_completes() {
    let dir = tempfile::tempdir().expect("tempdir");
    let token_file = dir.path().join("token");
    std::fs::write(&token_file, format!("{TOKEN}\n")).expect("token file");
    let run_dir = dir.path().join("run");
    let learner = Proc::spawn("learner", learner_cmd(&run_dir, "127.0.0.1:0", &["--token-file", token_file.to_str().expect("path")]));
    let url = format!("http://{}", wait_for_address(&run_dir, &learner, Duration::from_secs(120)));

    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime");
    rt.block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(url.clone()).expect("url").connect().await.expect("connect");
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
        let serving = health.check(tonic_health::pb::HealthCheckRequest { service: String::new() }).await.expect("health needs no token");
        assert_eq!(serving.into_inner().status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
        for token in [None, Some("another-token-0123456789abcdef")] {
            let auth = awet_proto::auth::Bearer::new(token).expect("bearer");
            let mut c = LearnerClient::with_interceptor(channel.clone(), auth);
            let what = format!("token {token:?}");
            let code = |r: Result<(), tonic::Status>| r.err().map(|s| s.code());
            assert_eq!(code(c.register(pb::RegisterRequest { actor_id: 0, transport: "grpc".into(), previous_session: Vec::new() }).await.map(|_| ())), Some(tonic::Code::Unauthenticated), "register, {what}");
            assert_eq!(code(c.status(pb::StatusRequest {}).await.map(|_| ())), Some(tonic::Code::Unauthenticated), "status, {what}");
            assert_eq!(code(c.subscribe_weights(pb::WeightsRequest { actor_id: 0 }).await.map(|_| ())), Some(tonic::Code::Unauthenticated), "weights, {what}");
            let submit = c.submit_rollouts(tokio_stream::iter(Vec::<pb::ActorMessage>::new())).await.map(|_| ());
            assert_eq!(code(submit), Some(tonic::Code::Unauthenticated), "submit, {what}");
        }
    });

    // `awet status` without the token fails; with it, it answers.
    let status = |with: bool| {
        let mut cmd = Command::new(bin("awet"));
        cmd.args(["status", "--json", "--learner", &url]).env_remove("AWET_TOKEN");
        if with {
            cmd.env("AWET_TOKEN", TOKEN);
        }
        cmd.output().expect("awet status")
    };
    let refused = status(false);
    assert!(!refused.status.success() && String::from_utf8_lossy(&refused.stderr).contains("bearer token"), "{}", String::from_utf8_lossy(&refused.stderr));
    let answered = status(true);
    assert!(answered.status.success(), "{}", String::from_utf8_lossy(&answered.stderr));

    // An actor with the token trains the run to its end.
    let mut cmd = Command::new(bin("actor"));
    cmd.current_dir(repo_root()).args(["--id", "0", "--learner", &url, "--transport", "grpc", "--patience", "120", "--token-file"]).arg(&token_file);
    let actor = Proc::spawn("actor 0", cmd);
    let (ok, summary) = actor.finish(Duration::from_secs(300));
    assert!(ok, "the actor with the token failed");
    assert!(summary.contains("\"finished\":true"), "{summary}");
    let (ok, _) = learner.finish(Duration::from_secs(120));
    assert!(ok, "the learner failed");
    assert_eq!(read_json(&run_dir.join("report.json"))["episodes"], 3);
}

#[test]
fn a_non_loopback_learner_without_a_token_refuses_to_start() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = learner_cmd(&dir.path().join("run"), "0.0.0.0:0", &[]).env_remove("AWET_TOKEN").output().expect("learner");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(64), "{err}");
    assert!(err.contains("not a loopback address") && err.contains("--token-file") && err.contains("--insecure"), "{err}");
    // A token that is too short is refused by name.
    let short = dir.path().join("short");
    std::fs::write(&short, "abc\n").expect("write");
    let out = learner_cmd(&dir.path().join("run2"), "127.0.0.1:0", &["--token-file", short.to_str().expect("path")]).output().expect("learner");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(64), "{err}");
    assert!(err.contains("at least 16"), "{err}");
}

/// PEM files for the TLS tests: a CA, the learner's certificate (for 127.0.0.1) and a client
/// certificate it signed, and a second CA that signed neither.
struct Pki {
    ca: std::path::PathBuf,
    cert: std::path::PathBuf,
    key: std::path::PathBuf,
    client_cert: std::path::PathBuf,
    client_key: std::path::PathBuf,
    other_ca: std::path::PathBuf,
}

fn pki(dir: &Path, names: &[&str]) -> Pki {
    use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair};
    let ca = |name: &str| {
        let mut params = CertificateParams::new(Vec::<String>::new()).expect("params");
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        params.distinguished_name.push(DnType::CommonName, name);
        let key = KeyPair::generate().expect("key");
        let cert = params.self_signed(&key).expect("self-signed");
        (cert.pem(), Issuer::new(params, key))
    };
    let (ca_pem, issuer) = ca("awet test CA");
    let (other_pem, _) = ca("another CA");
    let leaf = |names: Vec<String>| {
        let key = KeyPair::generate().expect("key");
        let cert = CertificateParams::new(names).expect("params").signed_by(&key, &issuer).expect("signed");
        (cert.pem(), key.serialize_pem())
    };
    let (cert, key) = leaf(names.iter().map(|n| (*n).to_owned()).collect());
    let (client_cert, client_key) = leaf(vec!["actor".into()]);
    let write = |name: &str, text: &str| {
        let path = dir.join(name);
        std::fs::write(&path, text).expect("write a PEM file");
        path
    };
    Pki {
        ca: write("ca.pem", &ca_pem),
        cert: write("learner.pem", &cert),
        key: write("learner.key", &key),
        client_cert: write("actor.pem", &client_cert),
        client_key: write("actor.key", &client_key),
        other_ca: write("other-ca.pem", &other_pem),
    }
}

/// The secure set-up end to end, with real processes: a learner serving TLS with a token and
/// requiring client certificates (mTLS). Plain HTTP, a client that trusts another CA and a
/// client without a certificate are each refused; `awet status` and an actor with the CA, a
/// client certificate and the token work, and the actor trains the run to its end. TLS files
/// given for an http:// URL are a usage error.
#[test]
fn over_tls_with_a_token_and_client_certificates_the_run_completes() {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = pki(dir.path(), &["127.0.0.1", "localhost"]);
    let token_file = dir.path().join("token");
    std::fs::write(&token_file, format!("{TOKEN}\n")).expect("token file");
    let run_dir = dir.path().join("run");
    let path = |p: &Path| p.to_str().expect("path").to_owned();
    let tls = ["--token-file", &path(&token_file), "--tls-cert", &path(&p.cert), "--tls-key", &path(&p.key), "--tls-client-ca", &path(&p.ca)];
    let learner = Proc::spawn("learner", learner_cmd(&run_dir, "127.0.0.1:0", &tls));
    let address = wait_for_address(&run_dir, &learner, Duration::from_secs(120));
    let url = format!("https://{address}");

    let status = |url: &str, args: &[&Path]| {
        let mut cmd = Command::new(bin("awet"));
        cmd.args(["status", "--json", "--learner", url, "--token-file"]).arg(&token_file);
        for (flag, file) in ["--tls-ca", "--tls-cert", "--tls-key"].iter().zip(args) {
            cmd.arg(flag).arg(file);
        }
        cmd.output().expect("awet status")
    };
    let plain = status(&format!("http://{address}"), &[]);
    assert!(!plain.status.success(), "plain HTTP was answered");
    let wrong_ca = status(&url, &[&p.other_ca, &p.client_cert, &p.client_key]);
    assert!(!wrong_ca.status.success(), "a client trusting another CA was answered");
    let no_client_cert = status(&url, &[&p.ca]);
    assert!(!no_client_cert.status.success(), "a client without a certificate was answered");
    let ok = status(&url, &[&p.ca, &p.client_cert, &p.client_key]);
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    assert!(String::from_utf8_lossy(&ok.stdout).contains("\"phase\""));

    let usage = Command::new(bin("actor")).args(["--id", "0", "--learner", &format!("http://{address}"), "--tls-ca"]).arg(&p.ca).output().expect("actor");
    assert_eq!(usage.status.code(), Some(64), "{}", String::from_utf8_lossy(&usage.stderr));
    assert!(String::from_utf8_lossy(&usage.stderr).contains("not https"));

    let mut cmd = Command::new(bin("actor"));
    cmd.current_dir(repo_root()).args(["--id", "0", "--learner", &url, "--transport", "grpc", "--patience", "120", "--token-file"]).arg(&token_file);
    cmd.arg("--tls-ca").arg(&p.ca).arg("--tls-cert").arg(&p.client_cert).arg("--tls-key").arg(&p.client_key);
    let actor = Proc::spawn("actor 0", cmd);
    let (ok, summary) = actor.finish(Duration::from_secs(300));
    assert!(ok, "the actor over TLS failed");
    assert!(summary.contains("\"finished\":true"), "{summary}");
    let (ok, _) = learner.finish(Duration::from_secs(120));
    assert!(ok, "the learner failed");
    assert_eq!(read_json(&run_dir.join("report.json"))["episodes"], 3);
}

/// Network namespaces for a test, deleted (with their veth links) when dropped.
struct Namespaces(Vec<String>);

impl Drop for Namespaces {
    fn drop(&mut self) {
        for ns in &self.0 {
            let _ = Command::new("ip").args(["netns", "del", ns]).status();
        }
    }
}

/// Runs `ip ARGS` (in namespace `ns` when given); the error names the command.
fn ip(ns: Option<&str>, args: &[&str]) -> Result<(), String> {
    let mut cmd = Command::new("ip");
    if let Some(ns) = ns {
        cmd.args(["netns", "exec", ns, "ip"]);
    }
    let out = cmd.args(args).output().map_err(|e| format!("ip {}: {e}", args.join(" ")))?;
    if out.status.success() { Ok(()) } else { Err(format!("ip {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim())) }
}

/// Three hosts: the learner's namespace, linked by its own veth pair to each of two actor
/// namespaces (10.77.1.0/24 and 10.77.2.0/24; the learner is .1 on both).
fn three_hosts() -> Result<(Namespaces, [String; 3]), String> {
    let id = std::process::id();
    let names = [format!("awet-l-{id}"), format!("awet-a1-{id}"), format!("awet-a2-{id}")];
    let mut made = Namespaces(Vec::new());
    for ns in &names {
        ip(None, &["netns", "add", ns])?;
        made.0.push(ns.clone());
        ip(Some(ns), &["link", "set", "lo", "up"])?;
    }
    for k in 1..=2 {
        let (here, there) = (format!("awl{k}-{id}"), format!("awa{k}-{id}"));
        ip(None, &["link", "add", &here, "type", "veth", "peer", "name", &there])?;
        ip(None, &["link", "set", &here, "netns", &names[0]])?;
        ip(None, &["link", "set", &there, "netns", &names[k]])?;
        for (ns, dev, addr) in [(&names[0], &here, format!("10.77.{k}.1/24")), (&names[k], &there, format!("10.77.{k}.2/24"))] {
            ip(Some(ns), &["addr", "add", &addr, "dev", dev])?;
            ip(Some(ns), &["link", "set", dev, "up"])?;
        }
    }
    Ok((made, names))
}

/// Multi-host for real: the learner in one network namespace and two actors in two others,
/// each over its own veth link, with TLS and a token (the learner listens on 0.0.0.0, as on a
/// network). Mid-run one actor's link is cut for 10 s and restored. The run finishes; every
/// kept rollout is stored once (D_A holds kept × T; the learner's per-actor counts are those
/// the actors shipped, less any refused as late) and both actors hear the end. Skipped, saying
/// so, where this machine cannot make network namespaces (it needs root and iproute2).
#[test]
fn across_network_namespaces_a_cut_link_loses_nothing() {
    let (_namespaces, names) = match three_hosts() {
        Ok(n) => n,
        Err(e) => {
            eprintln!("skipped: cannot make network namespaces here ({e})");
            return;
        }
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let p = pki(dir.path(), &["10.77.1.1", "10.77.2.1"]);
    let token_file = dir.path().join("token");
    std::fs::write(&token_file, format!("{TOKEN}\n")).expect("token file");
    let run_dir = dir.path().join("run");
    let path = |p: &Path| p.to_str().expect("path").to_owned();
    let budget: u64 = 40;
    let episodes = format!("online.episodes={budget}");
    let extra = ["--token-file", &path(&token_file), "--tls-cert", &path(&p.cert), "--tls-key", &path(&p.key), "--set", &episodes, "--set", "online.episode_steps=100", "--set", "trust.session_timeout_s=60"];
    let inner = learner_cmd(&run_dir, "0.0.0.0:0", &extra);
    let mut cmd = Command::new("ip");
    cmd.args(["netns", "exec", &names[0]]).arg(inner.get_program()).args(inner.get_args()).current_dir(repo_root());
    let learner = Proc::spawn("learner", cmd);
    let address = wait_for_address(&run_dir, &learner, Duration::from_secs(120));
    let port = address.rsplit(':').next().expect("a port").to_owned();
    let actor = |k: usize| {
        let mut cmd = Command::new("ip");
        cmd.args(["netns", "exec", &names[k]]).arg(bin("actor")).current_dir(repo_root());
        cmd.args(["--id", &k.to_string(), "--learner", &format!("https://10.77.{k}.1:{port}"), "--transport", "grpc", "--patience", "120", "--token-file"]).arg(&token_file);
        cmd.arg("--tls-ca").arg(&p.ca);
        Proc::spawn(&format!("actor {k}"), cmd)
    };
    let (a1, a2) = (actor(1), actor(2));
    a1.wait_for_line("registered", Duration::from_secs(120));
    std::thread::sleep(Duration::from_secs(2));
    let link = format!("awl1-{}", std::process::id());
    ip(Some(&names[0]), &["link", "set", &link, "down"]).expect("cut the link");
    std::thread::sleep(Duration::from_secs(10));
    ip(Some(&names[0]), &["link", "set", &link, "up"]).expect("restore the link");
    let (ok1, s1) = a1.finish(Duration::from_secs(300));
    let (ok2, s2) = a2.finish(Duration::from_secs(300));
    let (ok, _) = learner.finish(Duration::from_secs(120));
    assert!(ok && ok1 && ok2, "learner {ok}, actor 1 {ok1} ({s1}), actor 2 {ok2} ({s2})");
    for s in [&s1, &s2] {
        assert!(s.contains("\"finished\":true"), "{s}");
    }
    let status = read_json(&run_dir.join("status.json"));
    let n = |v: &serde_json::Value, field: &str| v[field].as_u64().unwrap_or_else(|| panic!("{field} in {v}"));
    assert_eq!((n(&status, "episodes_kept"), n(&status, "rejected")), (budget, 0), "{status}");
    assert_eq!(n(&status, "agent_buffer"), budget * 100, "D_A holds kept × T: nothing stored twice");
    let actors = status["actors"].as_array().expect("actors");
    assert_eq!(actors.iter().map(|a| n(a, "kept")).sum::<u64>(), budget, "{status}");
    for (k, s) in [(1, &s1), (2, &s2)] {
        let summary: serde_json::Value = serde_json::from_str(s.lines().last().unwrap_or_default()).expect("the actor's summary");
        let rec = actors.iter().find(|a| n(a, "id") == k).unwrap_or_else(|| panic!("actor {k} in {status}"));
        // Every rollout shipped arrived once: stored, or refused as late after the budget.
        assert_eq!(n(&summary, "kept"), n(rec, "kept") + n(rec, "late"), "actor {k}: {summary} vs {rec}");
    }
}
