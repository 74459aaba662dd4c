use super::*;
use std::io::Write;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Every example config in deploy/configs parses and validates.
#[test]
fn example_configs_parse() {
    for task in ["pendulum", "reacher", "pusher", "fetch_reach"] {
        let path = root().join(format!("deploy/configs/{task}.toml"));
        let cfg = Config::load(&path, &[]).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(cfg.task.as_str(), task);
    }
}

fn load_with(overrides: &[&str]) -> Result<Config, String> {
    let path = root().join("deploy/configs/reacher.toml");
    let o: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
    Config::load(&path, &o).map_err(|e| e.to_string())
}

/// Overrides reach nested fields; an unknown key or a bad range is refused by name.
#[test]
fn overrides_and_validation() {
    let c = load_with(&["online.episodes=300", "seed=2", "preset=reference"]).expect("valid");
    assert_eq!((c.online.episodes, c.seed, c.preset), (300, 2, Preset::Reference));
    let e = load_with(&["online.episode=3"]).err().unwrap_or_default();
    assert!(e.ends_with("override 'online.episode': no field 'online.episode'"), "{e}");
    let e = load_with(&["awet.c_e=1.5"]).err().unwrap_or_default();
    assert!(e.ends_with("awet.c_e must be in [0, 1], got 1.5"), "{e}");
    let e = load_with(&["online.policy_delay=0"]).err().unwrap_or_default();
    assert!(e.ends_with("online.policy_delay must be >= 1, got 0"), "{e}");
    let e = load_with(&["online.batch_size=300000"]).err().unwrap_or_default();
    assert!(e.ends_with("online.batch_size must be between 1 and online.buffer_size, got 300000"), "{e}");
    let e = load_with(&["task=cartpole"]).err().unwrap_or_default();
    assert!(e.contains("unknown variant `cartpole`"), "{e}");
    let e = load_with(&["service.listen=localhost"]).err().unwrap_or_default();
    assert!(e.contains("must be an address like 127.0.0.1:50051, got localhost") && e.contains("service.listen"), "{e}");
    let e = load_with(&["service.max_ahead_steps=10"]).err().unwrap_or_default();
    assert!(e.ends_with("service.max_ahead_steps must be at least online.episode_steps, got 10"), "{e}");
    let e = load_with(&["actors.local=2"]).err().unwrap_or_default();
    assert!(e.contains("must be 1 (environment in process) or 0") && e.contains("actors.local"), "{e}");
    let e = load_with(&["awet.dtw_band=-2"]).err().unwrap_or_default();
    assert!(e.contains("must be -1 (unconstrained) or a radius >= 0, got -2") && e.contains("awet.dtw_band"), "{e}");
    let c = load_with(&["awet.dtw_band=5", "actors.local=0", "service.listen=\"[::1]:7\""]).expect("valid");
    assert_eq!((c.dtw_band(), c.mode(), c.service.listen.port()), (Some(5), LearnerMode::Service, 7));
    let e = load_with(&["rlfd.method=\"awac\""]).err().unwrap_or_default();
    assert!(e.ends_with("rlfd.method = \"awac\" is a baseline of its own: set awet.enabled = false to run it"), "{e}");
    let e = load_with(&["awet.enabled=false", "rlfd.method=\"awac\"", "rlfd.awac_lambda=0"]).err().unwrap_or_default();
    assert!(e.ends_with("rlfd.awac_lambda must be positive, got 0"), "{e}");
    let e = load_with(&["network.obs_norm=\"zscore\""]).err().unwrap_or_default();
    assert!(e.contains("unknown variant `zscore`") && e.contains("network.obs_norm"), "{e}");
    let e = load_with(&["online.time_limit=\"truncate\""]).err().unwrap_or_default();
    assert!(e.contains("unknown variant `truncate`") && e.contains("online.time_limit"), "{e}");
    let e = load_with(&["online.sac_alpha=-1"]).err().unwrap_or_default();
    assert!(e.ends_with("online.sac_alpha must be positive, got -1"), "{e}");
    let c = load_with(&["online.q_e_tail=\"hold\""]).expect("valid");
    assert_eq!(c.online.q_e_tail, QeTail::Hold);
    assert_eq!(load_with(&[]).expect("valid").awet.q_norm, QNorm::None);
    let c = load_with(&["awet.q_norm=\"mean_abs\""]).expect("valid");
    assert_eq!(c.awet.q_norm, QNorm::MeanAbs);
    let e = load_with(&["awet.q_norm=\"max\""]).err().unwrap_or_default();
    assert!(e.contains("unknown variant `max`") && e.contains("awet.q_norm"), "{e}");
    let e = load_with(&["online.q_e_tail=\"hold\"", "online.gamma=1.0"]).err().unwrap_or_default();
    assert!(e.ends_with("online.gamma must be under 1 with online.q_e_tail = \"hold\", got 1"), "{e}");
    let ddpgfd = ["awet.enabled=false", "rlfd.method=\"ddpgfd\"", "algo=\"ddpg\""];
    let c = load_with(&[&ddpgfd[..], &["rlfd.n_step=10"]].concat()).expect("valid");
    assert_eq!((c.rlfd.n_step, c.rlfd.n_step_weight), (10, 1.0));
    let e = load_with(&[&ddpgfd[..], &["rlfd.n_step=0"]].concat()).err().unwrap_or_default();
    assert!(e.ends_with("rlfd.n_step must be between 1 and online.episode_steps, got 0"), "{e}");
    let e = load_with(&[&ddpgfd[..], &["rlfd.n_step=51"]].concat()).err().unwrap_or_default();
    assert!(e.ends_with("rlfd.n_step must be between 1 and online.episode_steps, got 51"), "{e}");
    let e = load_with(&[&ddpgfd[..], &["rlfd.n_step_weight=-1"]].concat()).err().unwrap_or_default();
    assert!(e.ends_with("rlfd.n_step_weight must be >= 0, got -1"), "{e}");
    let e = load_with(&["rlfd.n_step=5"]).err().unwrap_or_default();
    assert!(e.ends_with("rlfd.n_step = 5 is DDPGfD's n-step loss: it needs rlfd.method = \"ddpgfd\" and algo = \"ddpg\""), "{e}");
    let e = load_with(&["awet.enabled=false", "rlfd.method=\"ddpgfd\"", "algo=\"td3\"", "rlfd.n_step=5"]).err().unwrap_or_default();
    assert!(e.contains("it needs rlfd.method = \"ddpgfd\" and algo = \"ddpg\""), "{e}");
    let awac = ["awet.enabled=false", "rlfd.method=\"awac\"", "algo=\"sac\""];
    assert_eq!(load_with(&awac).expect("valid").rlfd.awac_policy, AwacPolicy::TanhGaussian);
    let c = load_with(&[&awac[..], &["rlfd.awac_policy=\"gaussian\""]].concat()).expect("valid");
    assert_eq!(c.rlfd.awac_policy, AwacPolicy::Gaussian);
    let e = load_with(&["awet.enabled=false", "rlfd.method=\"awac\"", "algo=\"td3\"", "rlfd.awac_policy=\"gaussian\""]).err().unwrap_or_default();
    assert!(e.contains("it needs rlfd.method = \"awac\" and algo = \"sac\""), "{e}");
    let e = load_with(&["rlfd.awac_policy=\"gaussian\""]).err().unwrap_or_default();
    assert!(e.contains("rlfd.awac_policy"), "{e}");
    let c = load_with(&[&awac[..], &["rlfd.awac_policy=\"gaussian_std_parameter\""]].concat()).expect("valid");
    assert_eq!(c.rlfd.awac_policy, AwacPolicy::GaussianStdParameter);
    let e = load_with(&["awet.enabled=false", "rlfd.method=\"ddpgfd\"", "algo=\"sac\"", "rlfd.awac_policy=\"gaussian_std_parameter\""]).err().unwrap_or_default();
    assert!(e.contains("rlfd.awac_policy = \"gaussian_std_parameter\" is AWAC's policy form"), "{e}");
    let c = load_with(&[&ddpgfd[..], &["rlfd.prioritized=true", "rlfd.per.alpha=0.6"]].concat()).expect("valid");
    assert!(c.rlfd.prioritized && c.rlfd.per.alpha == 0.6 && c.rlfd.per.beta == 1.0);
    let e = load_with(&[&awac[..], &["rlfd.prioritized=true"]].concat()).err().unwrap_or_default();
    assert!(e.contains("rlfd.prioritized") && e.contains("ddpgfd"), "{e}");
    let e = load_with(&["awet.enabled=false", "rlfd.method=\"ddpgfd\"", "algo=\"td3\"", "rlfd.prioritized=true"]).err().unwrap_or_default();
    assert!(e.contains("algo = \"ddpg\""), "one critic's TD errors set the priorities: {e}");
    let e = load_with(&[&ddpgfd[..], &["rlfd.prioritized=true", "rlfd.per.eps=0"]].concat()).err().unwrap_or_default();
    assert!(e.ends_with("rlfd.per.eps must be positive, got 0"), "{e}");
    let e = load_with(&[&ddpgfd[..], &["rlfd.per.beta=nan"]].concat()).err().unwrap_or_default();
    assert!(e.contains("rlfd.per.beta"), "{e}");
    let e = load_with(&[&ddpgfd[..], &["rlfd.per.gamma=1"]].concat()).err().unwrap_or_default();
    assert!(e.contains("gamma"), "an unknown key of [rlfd.per]: {e}");
    let e = load_with(&[&awac[..], &["rlfd.awac_policy=\"beta\""]].concat()).err().unwrap_or_default();
    assert!(e.contains("unknown variant `beta`") && e.contains("rlfd.awac_policy"), "{e}");
}

/// What `--print-config` writes (the text every run's hash is taken of) loads back to the
/// same config, the fields with richer types (`service.listen`, `awet.dtw_band`,
/// `actors.local`) written in the file's own forms.
#[test]
fn the_printed_config_loads_back_the_same() {
    for overrides in [vec![], vec!["awet.dtw_band=4", "actors.local=0", "service.listen=\"[::1]:0\""]] {
        let c = load_with(&overrides).expect("valid");
        let text = toml::to_string_pretty(&c).expect("serializes");
        assert!(text.contains(if overrides.is_empty() { "dtw_band = -1" } else { "dtw_band = 4" }), "{text}");
        let mut f = tempfile::NamedTempFile::new().expect("temp");
        write!(f, "{text}").expect("write");
        assert_eq!(Config::load(f.path(), &[]).expect("loads back"), c);
    }
}

/// An unknown field in the file is an error that names it.
#[test]
fn unknown_fields_are_refused() {
    let text = std::fs::read_to_string(root().join("deploy/configs/reacher.toml")).unwrap_or_default();
    let mut f = tempfile::NamedTempFile::new().expect("temp");
    write!(f, "{}", text.replace("[eval]", "[eval]\nevery_n = 3")).expect("write");
    let e = Config::load(f.path(), &[]).err().map(|e| e.to_string()).unwrap_or_default();
    assert!(e.contains("unknown field `every_n`"), "{e}");
}

/// `[checkpoint]` may be left out (its defaults, not printed) or set; `every` must be positive.
#[test]
fn the_checkpoint_section_is_optional() {
    let c = load_with(&[]).expect("valid");
    assert_eq!(c.checkpoint.every, 50);
    assert!(!toml::to_string_pretty(&c).unwrap_or_default().contains("checkpoint"), "the default is printed");
    let c = load_with(&["checkpoint.every=7"]).expect("valid");
    assert_eq!(c.checkpoint.every, 7);
    assert!(toml::to_string_pretty(&c).unwrap_or_default().contains("[checkpoint]"));
    let e = load_with(&["checkpoint.every=0"]).err().unwrap_or_default();
    assert!(e.contains("checkpoint.every must be positive"), "{e}");
}

/// A resumed run may change only the safe fields; the others are named.
#[test]
fn unsafe_changes_are_named() {
    let base = load_with(&[]).expect("valid");
    let safe = load_with(&["online.episodes=3000", "eval.every=5", "eval.episodes=20", "service.listen=\"0.0.0.0:1\"", "checkpoint.every=9"]).expect("valid");
    assert_eq!(safe.unsafe_changes(&base), Vec::<String>::new());
    let changed = load_with(&["online.gamma=0.9", "network.hidden=[64, 64]", "seed=3"]).expect("valid");
    assert_eq!(changed.unsafe_changes(&base), ["network.hidden", "online.gamma", "seed"]);
}
