//! `awet report`: the ledger as the paper's tables, significance tests and learning curves.
//!
//! Runs are grouped into settings by their ledger name without its `/seedN` suffix, and by
//! task and budget; each run's agent (base, AWET or not, preset, ablation switches) is read
//! from the `config.toml` of its run directory. A setting's row holds the runs of its newest
//! config only: a run whose config (seed aside) differs from the earlier runs of its setting,
//! as when a plan is rerun after a default changed, supersedes them, and the report counts
//! what it left out. The report has:
//!
//! - Table I's analogue: success mean ± std over seeds (sample std), mean return and wall
//!   time per setting, beside the paper's Table I row where the agent has one. Ablations and
//!   other bases are rows of their own, their switches named.
//! - The paper's Tables II–V laid out as the paper lays them out, with each cell's paired test
//!   against full AWET and the order of the means ([`tables`]).
//! - Paired Wilcoxon signed-rank tests between the settings of one task and budget, over the
//!   seeds both ran (exact two-sided p).
//! - One SVG per task: success against kept episodes, mean ± std over seeds, from each run's
//!   `eval.jsonl`.
//! - The training-time table.
//!
//! The Markdown replaces the block between [`BEGIN`] and [`END`] in the results page (appended
//! when the page has none), so the hand-written account around it stays.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context};
use awet_common::plot::{self, Panel, Series};

use crate::args::ReportArgs;
use crate::experiment::{plan_runs, read_ledger, sorted, Record};
use crate::{usage, Failure};

mod tables;

pub const BEGIN: &str = "<!-- awet report: begin (generated from the ledger by `awet report`; edits inside are overwritten) -->";
pub const END: &str = "<!-- awet report: end -->";

/// Table I's plan: its settings are the DDPGfD and AWAC cells, tuned overrides and all.
pub const TABLE_PLAN: &str = "deploy/plans/rlfd-table.toml";

const TASKS: [&str; 4] = ["pendulum", "reacher", "pusher", "fetch_reach"];

/// Overrides the agent's label already shows (or that every run of a setting varies).
const NAMED: [&str; 11] = ["seed", "online.episodes", "preset", "algo", "awet.enabled", "awet.advantage", "awet.early_termination", "awet.clip", "demos.count", "rlfd.method", "awet.q_norm"];

/// How a run was trained, from its `config.toml`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Agent {
    pub algo: String,
    pub awet: bool,
    pub preset: String,
    /// The RLfD baseline (`ddpgfd`, `awac`) when AWET is off; `none` otherwise.
    pub rlfd: String,
    /// The ablation switches away from the paper's AWET: `no_AA`, `no_ET`, `no C_clip`, …
    pub ablations: Vec<String>,
    /// `awet.q_norm = "mean_abs"`: the actor losses' critic terms divided by the batch's mean
    /// |Q| (a deviation from eq. 14 made for a task, not an ablation of the paper's).
    pub q_norm: bool,
}

impl Agent {
    /// The agent of a `config.toml`'s text.
    #[cfg(test)]
    pub fn from_config(text: &str) -> Option<Agent> {
        Agent::from_value(&toml::from_str(text).ok()?)
    }

    /// The agent of a parsed `config.toml`.
    fn from_value(v: &toml::Value) -> Option<Agent> {
        let get = |path: &[&str]| path.iter().try_fold(v, |x, p| x.get(p));
        let text = |path: &[&str]| get(path).and_then(|x| x.as_str()).map(str::to_owned);
        let awet = get(&["awet", "enabled"]).and_then(|x| x.as_bool()).unwrap_or(true);
        let mut ablations = Vec::new();
        if awet {
            match text(&["awet", "advantage"]).as_deref() {
                Some("none") => ablations.push("no_AA".to_owned()),
                Some(a) if a != "eq7" => ablations.push(format!("A_A = {a}")),
                _ => {}
            }
            if get(&["awet", "early_termination"]).and_then(|x| x.as_bool()) == Some(false) {
                ablations.push("no_ET".into());
            }
            if get(&["awet", "clip"]).and_then(|x| x.as_bool()) == Some(false) {
                ablations.push("no C_clip".into());
            }
            if let Some(n) = get(&["demos", "count"]).and_then(|x| x.as_integer()).filter(|&n| n != 100) {
                ablations.push(format!("{n} demos"));
            }
        }
        let rlfd = if awet { "none".to_owned() } else { text(&["rlfd", "method"]).unwrap_or_else(|| "none".into()) };
        let q_norm = awet && text(&["awet", "q_norm"]).is_some_and(|q| q != "none");
        Some(Agent { algo: text(&["algo"]).unwrap_or_else(|| "td3".into()), awet, preset: text(&["preset"]).unwrap_or_default(), rlfd, ablations, q_norm })
    }

    pub fn label(&self) -> String {
        let base = self.algo.to_uppercase();
        let mut l = match (self.awet, self.rlfd.as_str()) {
            (true, _) if self.q_norm => format!("AWET-{base} ({}, Q / mean |Q|)", self.preset),
            (true, _) => format!("AWET-{base} ({})", self.preset),
            (false, "ddpgfd") => format!("DDPGfD (on {base})"),
            (false, "awac") => format!("AWAC (on {base})"),
            _ => base,
        };
        for a in &self.ablations {
            l.push_str(", ");
            l.push_str(a);
        }
        l
    }

    /// The paper's number for this agent on `task` (2000 episodes, 10 runs), if one of its
    /// tables has it: Table I for the baselines and AWET-TD3; for AWET's ablations and other
    /// bases, Tables II–V (spec §8), named beside the number.
    pub fn paper(&self, task: &str) -> Option<&'static str> {
        let col = TASKS.iter().position(|t| *t == task)?;
        let ablations: Vec<&str> = self.ablations.iter().map(String::as_str).collect();
        let row: [Option<&'static str>; 4] = match (self.awet, self.algo.as_str(), self.rlfd.as_str(), ablations.as_slice()) {
            (true, "td3", _, []) => [Some("100% (−130.8)"), Some("100% (−1.9)"), Some("85±7% (−9.7)"), Some("88±11% (−2.0)")],
            (true, "td3", _, ["no_AA"]) => [Some("99.7% (Table IV)"), Some("96.9% (Table IV)"), Some("72.1% (Table IV), 70.8% (Table III)"), Some("61.2% (Table IV)")],
            (true, "td3", _, ["no_ET"]) => [Some("100% (Table IV)"), Some("97.5% (Table IV)"), Some("64.2% (Table IV)"), Some("47.8% (Table IV)")],
            (true, "td3", _, ["no_AA", "no_ET"]) => [Some("99.7% (Table IV)"), Some("99.0% (Table IV)"), Some("45.0% (Table IV)"), Some("48.0% (Table IV)")],
            (true, "td3", _, ["A_A = loss_ratio"]) => [None, None, Some("64.9% (Table III)"), None],
            (true, "td3", _, ["A_A = softmax"]) => [None, None, Some("55.4% (Table III)"), None],
            (true, "td3", _, ["no C_clip"]) => [None, None, Some("70.2% (Table III)"), None],
            (true, "td3", _, ["20 demos"]) => [None, None, Some("50.7% (Table II)"), None],
            (true, "td3", _, ["40 demos"]) => [None, None, Some("64.3% (Table II)"), None],
            (true, "td3", _, ["60 demos"]) => [None, None, Some("68.1% (Table II)"), None],
            (true, "td3", _, ["80 demos"]) => [None, None, Some("69.6% (Table II)"), None],
            (true, "ddpg", _, []) => [None, None, Some("82% (Table V)"), Some("84% (Table V)")],
            (true, "sac", _, []) => [None, None, Some("80% (Table V)"), Some("80% (Table V)")],
            (false, _, "ddpgfd", []) => [Some("92.4±11.4% (−145.1)"), Some("92.5±3.3% (−2.8)"), Some("47.8±13.4% (−14.0)"), Some("5.5±40.2% (−9.9)")],
            (false, _, "awac", []) => [Some("99.2±0.8% (−135.9)"), Some("100% (−2.2)"), Some("71.6±10.5% (−11.2)"), Some("65.6±18.2% (−3.1)")],
            (false, "ddpg", "none", []) => [Some("88.6±24% (−145.8)"), Some("91.8±5.2% (−3.4)"), Some("0% (−24.9)"), Some("0% (−11.4)")],
            (false, "td3", "none", []) => [Some("78.8±44% (−151.5)"), Some("82.8±10.5% (−4.3)"), Some("0.2% (−24.6)"), Some("0% (−10.8)")],
            (false, "sac", "none", []) => [Some("79.4±44% (−151.6)"), Some("32.4±4.4% (−7.3)"), Some("0% (−25.0)"), Some("0% (−11.3)")],
            _ => return None,
        };
        row[col]
    }
}

/// The runs of one setting (name without `/seedN`), task and budget.
#[derive(Debug)]
struct Group<'a> {
    setting: String,
    task: String,
    episodes: u64,
    agent: Option<Agent>,
    /// The newest run's `config.toml` without its seed; `None` while no run directory was read.
    config: Option<String>,
    runs: Vec<&'a Record>,
    /// Older runs left out because the setting's config changed after them.
    superseded: usize,
    /// Its runs are runs of Table I's plan (`awet report --table-plan`): the setting fills its
    /// agent's Table I cell whatever other overrides it has.
    in_plan: bool,
}

impl Group<'_> {
    fn label(&self) -> String {
        self.agent.as_ref().map_or_else(|| "(run directory missing)".into(), Agent::label)
    }
    fn success(&self) -> Vec<f64> {
        self.runs.iter().map(|r| 100.0 * r.success_rate).collect()
    }
}

fn setting_of(name: &str) -> &str {
    name.rsplit_once("/seed").map_or(name, |(s, _)| s)
}

fn task_order(t: &str) -> usize {
    TASKS.iter().position(|x| *x == t).unwrap_or(TASKS.len())
}

/// A config with its seed taken out: the runs of one setting share it.
fn without_seed(config: &toml::Value) -> String {
    let mut c = config.clone();
    if let Some(t) = c.as_table_mut() {
        t.remove("seed");
    }
    c.to_string()
}

/// The ledger's runs by setting, in ledger (finishing) order: a run whose config differs from
/// its setting's earlier runs (a plan rerun after a default changed, under the same names)
/// supersedes them, so one row never mixes two configs. A setting whose runs are runs of
/// `table_plan` (the same config file and overrides, in any order) is marked `in_plan`.
fn groups<'a>(records: &'a [Record], table_plan: &[(String, Vec<String>)]) -> Vec<Group<'a>> {
    let mut map: BTreeMap<(usize, String, u64, String), Group<'_>> = BTreeMap::new();
    for r in records {
        let setting = setting_of(&r.name).to_owned();
        let config: Option<toml::Value> = std::fs::read_to_string(Path::new(&r.run_dir).join("config.toml")).ok().and_then(|t| toml::from_str(&t).ok());
        // The budget is the config's: a run whose every later episode ET discarded stops at its
        // cap of attempts with fewer kept episodes, and still belongs to its setting.
        let budget = config.as_ref().and_then(|v| v.get("online")?.get("episodes")?.as_integer()).and_then(|n| u64::try_from(n).ok()).unwrap_or(r.episodes);
        let key = (task_order(&r.task), r.task.clone(), budget, setting.clone());
        let g = map.entry(key).or_insert_with(|| Group { setting, task: r.task.clone(), episodes: budget, agent: None, config: None, runs: Vec::new(), superseded: 0, in_plan: false });
        let fingerprint = config.as_ref().map(without_seed);
        if fingerprint.is_some() && g.config.is_some() && fingerprint != g.config {
            g.superseded += g.runs.len();
            g.runs.clear();
            g.agent = None;
        }
        if fingerprint.is_some() {
            g.config = fingerprint;
        }
        if g.agent.is_none() {
            g.agent = config.as_ref().and_then(Agent::from_value);
            if let Some(a) = &mut g.agent {
                // Any other override is part of the setting: name it, so the row is not read as
                // the plain agent (nor compared with the paper's).
                a.ablations.extend(r.overrides.iter().filter(|o| !NAMED.iter().any(|k| o.split('=').next() == Some(k))).cloned());
            }
        }
        // A rerun of the same seed under the same config keeps the newest.
        if let Some(i) = g.runs.iter().position(|x| x.seed == r.seed) {
            g.runs.remove(i);
            g.superseded += 1;
        }
        let overrides = sorted(&r.overrides);
        g.in_plan = table_plan.iter().any(|(config, o)| *config == r.config && *o == overrides);
        g.runs.push(r);
    }
    let mut out: Vec<Group<'_>> = map.into_values().collect();
    for g in &mut out {
        g.runs.sort_by_key(|r| r.seed);
    }
    out
}

/// Mean and sample standard deviation (0 for one value).
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 { v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (mean, var.sqrt())
}

/// `mean ± std` with `unit` and `digits` decimals, or the one value with "(one seed)": a
/// single run has no spread to show.
fn spread(v: &[f64], digits: usize, unit: &str) -> String {
    let (m, s) = mean_std(v);
    if v.len() > 1 { format!("{m:.digits$} ± {s:.digits$}{unit}") } else { format!("{m:.digits$}{unit} (one seed)") }
}

/// Wilcoxon's signed-rank test on paired differences: `(W+, exact two-sided p, n)`, with zero
/// differences dropped (Wilcoxon's convention) and tied |d| sharing their average rank; p
/// counts every one of the 2ⁿ sign assignments at least as far from n(n+1)/4 as W+. `None` past
/// 20 non-zero pairs; all-zero differences give p = 1.
pub fn wilcoxon(diffs: &[f64]) -> Option<(f64, f64, usize)> {
    let d: Vec<f64> = diffs.iter().copied().filter(|x| *x != 0.0).collect();
    let n = d.len();
    if n == 0 {
        return Some((0.0, 1.0, 0));
    }
    if n > 20 {
        return None;
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| d[a].abs().total_cmp(&d[b].abs()));
    let mut rank = vec![0.0; n];
    let mut i = 0;
    while i < n {
        let mut j = i;
        while j + 1 < n && d[order[j + 1]].abs() == d[order[i]].abs() {
            j += 1;
        }
        for k in i..=j {
            rank[order[k]] = (i + j) as f64 / 2.0 + 1.0;
        }
        i = j + 1;
    }
    // A fold from +0: `sum` of no ranks is −0, which would print as "-0".
    let w_plus: f64 = (0..n).filter(|&k| d[k] > 0.0).map(|k| rank[k]).fold(0.0, |a, r| a + r);
    let center = (n * (n + 1)) as f64 / 4.0;
    let far = (w_plus - center).abs() - 1e-9;
    let extreme = (0u32..1 << n).filter(|mask| {
        let w: f64 = (0..n).filter(|k| mask & (1 << k) != 0).map(|k| rank[k]).sum();
        (w - center).abs() >= far
    });
    Some((w_plus, extreme.count() as f64 / (1u64 << n) as f64, n))
}

/// A run's best evaluation, `(episodes_kept, success %)`, the first on ties (its `eval.jsonl`).
pub fn best(run_dir: &str) -> Option<(u64, f64)> {
    curve(run_dir)?.into_iter().fold(None, |b: Option<(u64, f64)>, p| if b.is_none_or(|b| p.1 > b.1) { Some(p) } else { b })
}

/// `(episodes_kept, success %)` of each evaluation in a run's `eval.jsonl`.
fn curve(run_dir: &str) -> Option<Vec<(u64, f64)>> {
    let text = std::fs::read_to_string(Path::new(run_dir).join("eval.jsonl")).ok()?;
    let points = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| Some((v["episodes_kept"].as_u64()?, 100.0 * v["success_rate"].as_f64()?)))
        .collect();
    Some(points)
}

/// One task's learning curves as SVG: mean success over seeds against kept episodes, with a
/// band of ± one standard deviation, at the evaluations every seed of a setting has.
fn plot(task: &str, groups: &[&Group<'_>]) -> Option<String> {
    let mut series = Vec::new();
    for g in groups {
        let curves: Vec<Vec<(u64, f64)>> = g.runs.iter().filter_map(|r| curve(&r.run_dir)).filter(|c| !c.is_empty()).collect();
        if curves.len() != g.runs.len() {
            continue;
        }
        let xs: Vec<u64> = curves[0].iter().map(|p| p.0).filter(|x| curves.iter().all(|c| c.iter().any(|p| p.0 == *x))).collect();
        let points: Vec<(f64, f64, f64)> = xs
            .iter()
            .map(|&x| {
                let v: Vec<f64> = curves.iter().filter_map(|c| c.iter().find(|p| p.0 == x).map(|p| p.1)).collect();
                let (m, s) = mean_std(&v);
                (x as f64, m, s)
            })
            .collect();
        if !points.is_empty() {
            series.push(Series { name: format!("{} — {} ({} seeds)", g.setting, g.label(), g.runs.len()), points });
        }
    }
    if series.is_empty() {
        return None;
    }
    let title = format!("{task}: success (§7, 100 test episodes) against kept episodes, mean ± std over seeds");
    plot::svg(&[Panel { title, unit: "%".into(), y_range: Some((0.0, 100.0)), series }], "kept episodes")
}

/// The distinct values, sorted, joined by "; " ("none" when there are none).
fn distinct<'a>(values: impl Iterator<Item = &'a str>) -> String {
    let mut v: Vec<&str> = values.collect();
    v.sort_unstable();
    v.dedup();
    if v.is_empty() { "none".to_owned() } else { v.join("; ") }
}

/// The report's Markdown; plots are written into `plots` and linked as `plots_link/TASK.svg`.
fn render(ledger: &Path, records: &[Record], table_plan: &[(String, Vec<String>)], plots: Option<(&Path, &str)>) -> anyhow::Result<String> {
    let gs = groups(records, table_plan);
    let mut md = String::new();
    let _ = writeln!(md, "## Ledger report\n");
    let _ = writeln!(
        md,
        "Generated by `awet report` from `{}`: {} finished runs in {} settings. Success is the final §7 evaluation \
         (deterministic policy, 100 test episodes of 100 steps); mean ± sample std over seeds. A seed marked \
         \"stopped at N kept\" used up its attempts (20 × the budget) with ET discarding its episodes, and counts \
         with its final evaluation. Machines: {}. Learner commits: {}.\n",
        ledger.display(),
        records.len(),
        gs.len(),
        distinct(records.iter().map(|r| r.machine.as_str())),
        distinct(records.iter().map(|r| if r.commit.is_empty() { "not recorded" } else { r.commit.as_str() })),
    );
    let _ = writeln!(md, "### Success by setting (Table I and the ablation tables)\n");
    let _ = writeln!(md, "| task | setting | agent | episodes | seeds | success | return | best evaluation, at episode | paper, 2000 episodes (Table I unless named) |");
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|");
    for g in &gs {
        let success = spread(&g.success(), 1, "%");
        let (ret, _) = mean_std(&g.runs.iter().map(|r| r.mean_return).collect::<Vec<_>>());
        let seeds: Vec<String> = g
            .runs
            .iter()
            .map(|r| if r.episodes < g.episodes { format!("{} (stopped at {} kept)", r.seed, r.episodes) } else { r.seed.to_string() })
            .collect();
        // A setting of Table I's plan is the paper's agent, its tuning overrides aside.
        let paper = g.agent.as_ref().and_then(|a| if g.in_plan { Agent { ablations: Vec::new(), ..a.clone() }.paper(&g.task) } else { a.paper(&g.task) }).unwrap_or("–");
        // Each seed's best evaluation (the final stays the result): its success and episode.
        let bests: Vec<String> = g.runs.iter().filter_map(|r| best(&r.run_dir)).map(|(e, s)| format!("{s:.0}% at {e}")).collect();
        let bests = if bests.is_empty() { "–".to_owned() } else { bests.join(", ") };
        let _ = writeln!(md, "| {} | {} | {} | {} | {} | {success} | {ret:.2} | {bests} | {paper} |", g.task, g.setting, g.label(), g.episodes, seeds.join(", "));
    }
    let superseded: Vec<String> = gs.iter().filter(|g| g.superseded > 0).map(|g| format!("{} {} ({} episodes): {}", g.task, g.setting, g.episodes, g.superseded)).collect();
    if !superseded.is_empty() {
        let _ = writeln!(
            md,
            "\nOlder runs left out, superseded by a later run of the same setting and seed or by a later run whose config (seed aside) differs: {}.",
            superseded.join("; ")
        );
    }
    tables::render(&mut md, &gs);
    early_termination(&mut md, &gs);
    let _ = writeln!(md, "\n### Paired Wilcoxon signed-rank tests\n");
    let _ = writeln!(md, "Between settings of one task and budget, over the seeds both ran; with n pairs the smallest possible two-sided p is 2/2ⁿ (0.25 for 3 seeds), so 3 seeds cannot show significance at 0.05.\n");
    let _ = writeln!(md, "| task | episodes | A | B | seeds | mean A − B (points) | W+ | p |");
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|");
    let mut any = false;
    for (i, a) in gs.iter().enumerate() {
        for b in gs.iter().skip(i + 1).filter(|b| b.task == a.task && b.episodes == a.episodes) {
            let diffs: Vec<f64> = a.runs.iter().filter_map(|ra| b.runs.iter().find(|rb| rb.seed == ra.seed).map(|rb| 100.0 * (ra.success_rate - rb.success_rate))).collect();
            if diffs.is_empty() {
                continue;
            }
            any = true;
            let (md_, _) = mean_std(&diffs);
            match wilcoxon(&diffs) {
                Some((w, p, _)) => {
                    let _ = writeln!(md, "| {} | {} | {} | {} | {} | {md_:+.1} | {w} | {p:.3} |", a.task, a.episodes, a.setting, b.setting, diffs.len());
                }
                None => {
                    let _ = writeln!(md, "| {} | {} | {} | {} | {} | {md_:+.1} | – | – (over 20 pairs) |", a.task, a.episodes, a.setting, b.setting, diffs.len());
                }
            }
        }
    }
    if !any {
        let _ = writeln!(md, "| – | | no two settings share a task, a budget and a seed yet | | | | | |");
    }
    let _ = writeln!(md, "\n### Training time\n");
    let _ = writeln!(md, "Wall time of whole runs (offline stage, online episodes and every evaluation), mean ± sample std over seeds.\n");
    let _ = writeln!(md, "| task | setting | episodes | wall time | per 100 kept episodes |");
    let _ = writeln!(md, "|---|---|---|---|---|");
    for g in &gs {
        let walls: Vec<f64> = g.runs.iter().map(|r| r.wall_seconds).collect();
        let (m, _) = mean_std(&walls);
        let _ = writeln!(md, "| {} | {} | {} | {} | {:.0} s |", g.task, g.setting, g.episodes, spread(&walls, 0, " s"), 100.0 * m / g.episodes.max(1) as f64);
    }
    if let Some((dir, link)) = plots {
        let _ = writeln!(md, "\n### Learning curves\n");
        std::fs::create_dir_all(dir).with_context(|| format!("plots directory {}", dir.display()))?;
        let mut drawn = 0;
        for task in TASKS {
            let of_task: Vec<&Group<'_>> = gs.iter().filter(|g| g.task == task).collect();
            if let Some(svg) = plot(task, &of_task) {
                let path = dir.join(format!("{task}.svg"));
                std::fs::write(&path, svg).with_context(|| format!("writing {}", path.display()))?;
                let _ = writeln!(md, "![{task}]({link}/{task}.svg)\n");
                drawn += 1;
            }
        }
        if drawn == 0 {
            let _ = writeln!(md, "No run directory with `eval.jsonl` was found for any ledger run.");
        }
    }
    Ok(md)
}

/// Episodes ET discarded in a run (its `report.json`), if the file says.
fn discarded(r: &Record) -> Option<u64> {
    let text = std::fs::read_to_string(Path::new(&r.run_dir).join("report.json")).ok()?;
    serde_json::from_str::<serde_json::Value>(&text).ok()?.get("discarded")?.as_u64()
}

/// The settings with ET on: what it discarded per seed and as a share of the attempted
/// episodes; and, per task, whether it discarded anything at all (on some tasks it never fires,
/// and then their rows without ET differ from the others by the runs' chance alone).
fn early_termination(md: &mut String, gs: &[Group<'_>]) {
    let with_et: Vec<(&Group<'_>, Vec<Option<u64>>)> = gs
        .iter()
        .filter(|g| g.agent.as_ref().is_some_and(|a| a.awet && !a.ablations.iter().any(|x| x == "no_ET")))
        .map(|g| (g, g.runs.iter().map(|r| discarded(r)).collect()))
        .collect();
    if with_et.is_empty() {
        return;
    }
    let _ = writeln!(md, "\n### Early termination: episodes discarded\n");
    let _ = writeln!(md, "Settings with ET on, from each run's `report.json`: the episodes ET discarded per seed, and their share of the episodes attempted (kept + discarded) over the seeds.\n");
    let _ = writeln!(md, "| task | setting | episodes | discarded per seed | share of attempts |");
    let _ = writeln!(md, "|---|---|---|---|---|");
    for (g, d) in &with_et {
        let per_seed: Vec<String> = g.runs.iter().zip(d).map(|(r, d)| format!("{}: {}", r.seed, d.map_or("–".to_owned(), |n| n.to_string()))).collect();
        let (gone, kept): (u64, u64) = g.runs.iter().zip(d).filter_map(|(r, d)| d.map(|n| (n, r.episodes))).fold((0, 0), |(a, b), (n, k)| (a + n, b + k));
        let share = if gone + kept == 0 { "–".to_owned() } else { format!("{:.1}%", 100.0 * gone as f64 / (gone + kept) as f64) };
        let _ = writeln!(md, "| {} | {} | {} | {} | {share} |", g.task, g.setting, g.episodes, per_seed.join(", "));
    }
    let mut tasks: Vec<&str> = with_et.iter().map(|(g, _)| g.task.as_str()).collect();
    tasks.dedup();
    // The runs' discards on `task`, of one base or of all.
    let runs = |task: &str, algo: Option<&str>| -> Vec<Option<u64>> {
        with_et.iter().filter(|(g, _)| g.task == task && algo.is_none_or(|a| g.agent.as_ref().is_some_and(|x| x.algo == a))).flat_map(|(_, d)| d.iter().copied()).collect()
    };
    let none = |runs: &[Option<u64>]| !runs.is_empty() && runs.iter().all(|d| *d == Some(0));
    for task in tasks {
        let all = runs(task, None);
        if none(&all) {
            let _ = writeln!(md, "\nOn {task}, ET discarded no episode in any of its {} runs with ET on: there, the rows without ET differ from those with it by the runs' chance, not by ET.", all.len());
            continue;
        }
        // Where it fired on some base, the bases on which it never did.
        let mut algos: Vec<&str> = with_et.iter().filter(|(g, _)| g.task == task).filter_map(|(g, _)| g.agent.as_ref().map(|a| a.algo.as_str())).collect();
        algos.sort_unstable();
        algos.dedup();
        for algo in algos {
            let of_base = runs(task, Some(algo));
            if none(&of_base) {
                let base = algo.to_uppercase();
                let _ = writeln!(
                    md,
                    "\nOn {task} with the {base} base, ET discarded no episode in any of its {} runs with ET on: it did not change those runs, and a {base} row without ET differs from them by the runs' chance only.",
                    of_base.len()
                );
            }
        }
    }
}

/// `page` with the block between the markers replaced by `block` (appended if it has none).
pub fn splice(page: &str, block: &str) -> Result<String, String> {
    let wrapped = format!("{BEGIN}\n\n{}\n{END}", block.trim_end());
    match (page.find(BEGIN), page.find(END)) {
        (Some(b), Some(e)) if b < e => Ok(format!("{}{wrapped}{}", &page[..b], &page[e + END.len()..])),
        (None, None) => Ok(format!("{}\n\n{wrapped}\n", page.trim_end())),
        _ => Err("its report markers are out of order or one is missing".into()),
    }
}

/// A path to `target` as seen from the directory `from` (both relative to the same root).
fn link(from: &Path, target: &Path) -> String {
    let from: Vec<_> = from.components().collect();
    let to: Vec<_> = target.components().collect();
    let common = from.iter().zip(&to).take_while(|(a, b)| a == b).count();
    let mut p = PathBuf::new();
    for _ in common..from.len() {
        p.push("..");
    }
    for c in &to[common..] {
        p.push(c);
    }
    p.display().to_string()
}

pub fn run(a: ReportArgs) -> Result<(), Failure> {
    let records = read_ledger(&a.ledger)?;
    if records.is_empty() {
        return Err(usage(anyhow!("ledger {} holds no finished runs (run `awet experiment --plan FILE` first)", a.ledger.display())));
    }
    let page_dir = a.results.parent().unwrap_or(Path::new(""));
    let rel = link(page_dir, &a.plots);
    // Without the default plan, Table I's cells take settings with no other override only; a
    // plan named on the command line must be there.
    let table_plan = if a.table_plan.exists() || a.table_plan != Path::new(TABLE_PLAN) { plan_runs(&a.table_plan)? } else { Vec::new() };
    let md = render(&a.ledger, &records, &table_plan, (!a.print).then_some((a.plots.as_path(), rel.as_str())))?;
    if a.print {
        print!("{md}");
        return Ok(());
    }
    let page = match std::fs::read_to_string(&a.results) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => "# Results\n".to_owned(),
        Err(e) => return Err(anyhow!("results page {}: {e}", a.results.display()).into()),
    };
    let out = splice(&page, &md).map_err(|e| usage(anyhow!("results page {}: {e}", a.results.display())))?;
    std::fs::write(&a.results, out).with_context(|| format!("writing {}", a.results.display()))?;
    println!("wrote {} ({} runs) and its plots in {}", a.results.display(), records.len(), a.plots.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Exact p by hand: 5 positive differences give W+ = 15 and only the all-plus and all-minus
    /// assignments are as extreme: p = 2/32. Mixed signs with a tie: d = [1, −1, 2] has ranks
    /// 1.5, 1.5, 3 and W+ = 4.5 against a centre of 3; the sums 0, 1.5, 1.5, 4.5, 4.5, 6 are as far
    /// (3 and 3 are not): p = 6/8.
    #[test]
    fn wilcoxon_exact_by_hand() {
        assert_eq!(wilcoxon(&[1.0, 2.0, 3.0, 4.0, 5.0]), Some((15.0, 2.0 / 32.0, 5)));
        assert_eq!(wilcoxon(&[-1.0, -2.0, -3.0]), Some((0.0, 0.25, 3)));
        assert_eq!(wilcoxon(&[1.0, -1.0, 2.0]), Some((4.5, 0.75, 3)));
        assert_eq!(wilcoxon(&[0.0, 0.0]), Some((0.0, 1.0, 0)));
        assert_eq!(wilcoxon(&[1.0, 0.0, 2.0]).map(|w| w.2), Some(2), "zeros are dropped");
        assert_eq!(wilcoxon(&[-1.0, -2.0]).map(|w| format!("{}", w.0)).as_deref(), Some("0"), "no positive pair: W+ is 0, not -0");
    }

    /// A ledger record of a run whose directory under `dir` holds `config` and a two-point
    /// `eval.jsonl` ending at `rate`.
    fn record(dir: &Path, name: &str, seed: u64, rate: f64, config: &str, episodes: u64, commit: &str) -> Record {
        static RUNS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let run_dir = dir.join(format!("{name}-{seed}-{}", RUNS.fetch_add(1, std::sync::atomic::Ordering::Relaxed)));
        std::fs::create_dir_all(&run_dir).expect("mkdir");
        std::fs::write(run_dir.join("config.toml"), format!("seed = {seed}\n{config}")).expect("config");
        std::fs::write(run_dir.join("eval.jsonl"), format!("{{\"episodes_kept\":0,\"success_rate\":0.0}}\n{{\"episodes_kept\":10,\"success_rate\":{rate}}}\n")).expect("eval");
        let awet = !config.contains("enabled = false");
        Record {
            hash: format!("{name}{seed}"),
            name: format!("{name}/seed{seed}"),
            config: "c.toml".into(),
            overrides: vec![format!("seed={seed}")],
            seed,
            task: "reacher".into(),
            preset: "reference".into(),
            awet,
            episodes,
            success_rate: rate,
            mean_return: -2.0,
            eval_episodes: 100,
            wall_seconds: 50.0,
            run_dir: run_dir.display().to_string(),
            finished_at: 0,
            machine: "test".into(),
            commit: commit.into(),
            best_success_rate: None,
            best_at_episode: None,
        }
    }

    /// Two settings × two seeds through the whole report: rows with mean ± std, one paired
    /// test over the shared seeds, and a plot of the curves read from the run directories.
    /// ET's discards by setting, and the note for a task where it never fired.
    #[test]
    fn early_termination_is_read_from_the_runs() {
        let dir = tempfile::tempdir().expect("tempdir");
        let config = "algo = \"td3\"\npreset = \"paper\"\n[awet]\nenabled = true\n[online]\nepisodes = 10\n";
        let records: Vec<Record> = (0..2).map(|seed| record(dir.path(), "r-awet", seed, 0.9, config, 10, "")).collect();
        let write = |r: &Record, n: u64| std::fs::write(Path::new(&r.run_dir).join("report.json"), format!("{{\"discarded\": {n}}}")).expect("report");
        for r in &records {
            write(r, 0);
        }
        let md = render(Path::new("ledger.jsonl"), &records, &[], None).expect("render");
        assert!(md.contains("| reacher | r-awet | 10 | 0: 0, 1: 0 | 0.0% |"), "{md}");
        assert!(md.contains("On reacher, ET discarded no episode in any of its 2 runs with ET on"), "{md}");
        write(&records[1], 10);
        let md = render(Path::new("ledger.jsonl"), &records, &[], None).expect("render");
        assert!(md.contains("| reacher | r-awet | 10 | 0: 0, 1: 10 | 33.3% |"), "{md}");
        assert!(!md.contains("ET discarded no episode"), "{md}");
        // ET fired with one base and never with the other: said of that base only.
        let ddpg = config.replace("\"td3\"", "\"ddpg\"");
        let mut records = records;
        records.push(record(dir.path(), "r-awet-ddpg", 0, 0.5, &ddpg, 10, ""));
        write(&records[2], 0);
        let md = render(Path::new("ledger.jsonl"), &records, &[], None).expect("render");
        assert!(md.contains("On reacher with the DDPG base, ET discarded no episode in any of its 1 runs with ET on"), "{md}");
        assert!(!md.contains("with the TD3 base"), "{md}");
    }

    #[test]
    fn report_from_a_ledger() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut records = Vec::new();
        for (name, awet, rates) in [("r-awet", true, [0.9, 0.7]), ("r-td3", false, [0.5, 0.3])] {
            for (seed, rate) in rates.iter().enumerate() {
                let config = format!("algo = \"td3\"\npreset = \"reference\"\n[awet]\nenabled = {awet}\n[online]\nepisodes = 10\n");
                // TD3's seed 1 stopped short of its budget (its attempts ran out).
                let episodes = if !awet && seed == 1 { 7 } else { 10 };
                records.push(record(dir.path(), name, seed as u64, *rate, &config, episodes, if seed == 0 { "0123456789ab" } else { "" }));
            }
        }
        let plots = dir.path().join("plots");
        let md = render(Path::new("ledger.jsonl"), &records, &[], Some((&plots, "plots"))).expect("render");
        assert!(md.contains("| reacher | r-awet | AWET-TD3 (reference) | 10 | 0, 1 | 80.0 ± 14.1% | -2.00 | 90% at 10, 70% at 10 | 100% (−1.9) |"), "{md}");
        assert!(md.contains("| reacher | r-td3 | TD3 | 10 | 0, 1 (stopped at 7 kept) | 40.0 ± 14.1% |"), "{md}");
        assert!(md.contains("| reacher | r-awet | 10 | 50 ± 0 s | 500 s |"), "{md}");
        assert!(md.contains("Machines: test. Learner commits: 0123456789ab; not recorded."), "{md}");
        assert!(!md.contains("Older runs left out"), "{md}");
        // One run has no spread to show.
        assert_eq!((spread(&[15.0], 1, "%").as_str(), spread(&[90.0, 70.0], 1, "%").as_str()), ("15.0% (one seed)", "80.0 ± 14.1%"));
        assert!(md.contains("| reacher | 10 | r-awet | r-td3 | 2 | +40.0 | 3 | 0.500 |"), "{md}");
        let svg = std::fs::read_to_string(plots.join("reacher.svg")).expect("plot");
        assert_eq!(svg.matches("<polyline").count(), 2);
        assert!(md.contains("![reacher](plots/reacher.svg)"));
    }

    /// A plan rerun after a config default changed, under the same setting names: the row
    /// holds only the runs of the newest config, never a mix, and says what it left out.
    #[test]
    fn a_changed_config_supersedes_older_runs() {
        let dir = tempfile::tempdir().expect("tempdir");
        let old = "algo = \"td3\"\npreset = \"paper\"\n[offline]\nlambda1 = 0.005\n[online]\nepisodes = 10\n";
        let new = "algo = \"td3\"\npreset = \"paper\"\n[offline]\nlambda1 = 0.0\n[online]\nepisodes = 10\n";
        let records = vec![
            record(dir.path(), "r", 0, 0.5, old, 10, ""),
            record(dir.path(), "r", 1, 0.7, old, 10, ""),
            record(dir.path(), "r", 2, 0.6, old, 10, ""),
            record(dir.path(), "r", 0, 0.9, new, 10, ""),
            record(dir.path(), "r", 1, 1.0, new, 10, ""),
        ];
        let md = render(Path::new("ledger.jsonl"), &records, &[], None).expect("render");
        assert!(md.contains("| reacher | r | AWET-TD3 (paper) | 10 | 0, 1 | 95.0 ± 7.1% |"), "{md}");
        assert!(md.contains("the same setting and seed or by a later run whose config (seed aside) differs: reacher r (10 episodes): 3."), "{md}");
    }

    /// Table II from Pusher runs: each cell at the plan's budget beside the paper's, a cell
    /// with no runs as "–", the paired test against full AWET; a run at another budget, or with
    /// an override the paper's cell does not have, stays out of the table.
    #[test]
    fn ablation_tables_from_a_ledger() {
        let dir = tempfile::tempdir().expect("tempdir");
        let base = "algo = \"td3\"\npreset = \"reference\"\n[awet]\nenabled = true\n[online]\nepisodes = 1000\n";
        let demos20 = format!("{base}[demos]\ncount = 20\n");
        let mut records = Vec::new();
        for (seed, (full, few)) in [(0.2, 0.5), (0.3, 0.6), (0.1, 0.4)].into_iter().enumerate() {
            records.push(record(dir.path(), "p-awet", seed as u64, full, base, 1000, ""));
            records.push(record(dir.path(), "p-demos20", seed as u64, few, &demos20, 1000, ""));
            // The same agents at another budget, and with an extra override.
            records.push(record(dir.path(), "p-demos20-500", seed as u64, 0.9, &demos20.replace("1000", "500"), 500, ""));
            let mut other = record(dir.path(), "p-awet-tn0", seed as u64, 0.9, base, 1000, "");
            other.overrides.push("online.target_noise=0".into());
            records.push(other);
        }
        for r in &mut records {
            r.task = "pusher".into();
        }
        let md = render(Path::new("ledger.jsonl"), &records, &[], None).expect("render");
        assert!(
            md.contains("| Pusher | 50.0 ± 10.0% (3) · paper 50.7% | – · paper 64.3% | – · paper 68.1% | – · paper 69.6% | 20.0 ± 10.0% (3) · paper 85% |"),
            "{md}"
        );
        assert!(md.contains("Against full AWET: 20: +30.0 points over 3 seeds, W+ = 6, p = 0.250."), "{md}");
        assert!(md.contains("| Pusher | – · paper 70.8% | – · paper 64.9% | – · paper 55.4% | 20.0 ± 10.0% (3) · paper 85% | – · paper 70.2% |"), "{md}");
        assert!(!md.contains("By mean: Pusher"), "a row with cells missing is not ordered: {md}");
    }

    #[test]
    fn table_one_per_budget() {
        let dir = tempfile::tempdir().expect("tempdir");
        let awet = |n: u64| format!("algo = \"td3\"\npreset = \"paper\"\n[awet]\nenabled = true\n[online]\nepisodes = {n}\n");
        let scratch = "algo = \"td3\"\npreset = \"paper\"\n[awet]\nenabled = false\n[online]\nepisodes = 2000\n";
        let awac = "algo = \"sac\"\npreset = \"paper\"\n[awet]\nenabled = false\n[rlfd]\nmethod = \"awac\"\n[online]\nepisodes = 1000\n";
        let mut records = Vec::new();
        for seed in 0..10u64 {
            records.push(record(dir.path(), "r-awet-2000", seed, 1.0, &awet(2000), 2000, ""));
            records.push(record(dir.path(), "r-td3-2000", seed, 0.5 + 0.01 * seed as f64, scratch, 2000, ""));
        }
        for seed in 0..3u64 {
            records.push(record(dir.path(), "r-awet-1000", seed, 0.9, &awet(1000), 1000, ""));
            records.push(record(dir.path(), "r-awac-1000", seed, 0.2 + 0.1 * seed as f64, awac, 1000, ""));
            // A sweep's setting is not Table I's AWAC cell.
            let mut swept = record(dir.path(), "r-awac-l01-1000", seed, 0.99, awac, 1000, "");
            swept.overrides.push("rlfd.awac_lambda=0.1".into());
            records.push(swept);
        }
        let md = render(Path::new("ledger.jsonl"), &records, &[], None).expect("render");
        let at = |n: &str| md.find(&format!("**Table I at {n} episodes**")).unwrap_or_else(|| panic!("no Table I at {n}: {md}"));
        assert!(at("1000") < at("2000"), "budgets in order");
        assert!(md.contains("| AWAC (on SAC) | – · paper 99.2% | 30.0 ± 10.0% (3) · paper 100% | – · paper 71.6% | – · paper 65.6% |"), "{md}");
        assert!(md.contains("| AWET-TD3 | – · paper 100% | 100.0 ± 0.0% (10) · paper 100% | – · paper 85% | – · paper 88% |"), "{md}");
        assert!(md.contains("| TD3 | – · paper 78.8% | 54.5 ± 3.0% (10) · paper 82.8% |"), "{md}");
        assert!(md.contains("AWAC (on SAC), Reacher: -60.0 points over 3 seeds, W+ = 0, p = 0.250"), "{md}");
        assert!(md.contains("TD3, Reacher: -45.5 points over 10 seeds, W+ = 0, p = 0.002"), "ten seeds can show it: {md}");
        let table_1000 = &md[at("1000")..at("2000")];
        assert!(!table_1000.contains("| TD3 |") && !table_1000.contains("| DDPG |"), "rows without a run at a budget are left out: {table_1000}");
    }

    /// Table I's plan picks the baseline's cell: its tuned setting (overrides in another order
    /// than the ledger's) over a plain one with more seeds, with the paper's cell beside it in
    /// the table of every setting; a sweep point off the plan stays out. A plan file named on
    /// the command line that is not there is an error, not an empty plan.
    #[test]
    fn table_one_takes_the_plans_settings() {
        let dir = tempfile::tempdir().expect("tempdir");
        let awac = "algo = \"sac\"\npreset = \"paper\"\n[awet]\nenabled = false\n[rlfd]\nmethod = \"awac\"\n[online]\nepisodes = 1000\n";
        let tuned = ["rlfd.awac_lambda=0.1", "rlfd.awac_weights=\"exp_clip\""];
        let mut records = Vec::new();
        for seed in 0..3u64 {
            records.push(record(dir.path(), "r-awac-1000", seed, 0.2, awac, 1000, ""));
        }
        for seed in 0..2u64 {
            let mut r = record(dir.path(), "r-awac-tuned-1000", seed, 0.8, awac, 1000, "");
            r.overrides = [tuned[1], tuned[0]].iter().map(|o| o.to_string()).chain([format!("seed={seed}")]).collect();
            records.push(r);
            let mut off = record(dir.path(), "r-awac-l1-1000", seed, 0.99, awac, 1000, "");
            off.overrides = vec!["rlfd.awac_lambda=1.0".into(), format!("seed={seed}")];
            records.push(off);
        }
        let plan_file = dir.path().join("table.toml");
        std::fs::write(
            &plan_file,
            format!("[[setting]]\nname = \"awac\"\nconfig = \"c.toml\"\nset = [{}]\nseeds = [0, 1, 2]\n", tuned.iter().map(|o| format!("{o:?}")).collect::<Vec<_>>().join(", ")),
        )
        .expect("plan");
        let plan = plan_runs(&plan_file).expect("plan runs");
        let md = render(Path::new("ledger.jsonl"), &records, &plan, None).expect("render");
        assert!(md.contains("| AWAC (on SAC) | – · paper 99.2% | 80.0 ± 0.0% (2) · paper 100% |"), "{md}");
        assert!(md.contains("| r-awac-tuned-1000 | AWAC (on SAC), rlfd.awac_weights=\"exp_clip\", rlfd.awac_lambda=0.1 | 1000 | 0, 1 | 80.0 ± 0.0% | -2.00 | 80% at 10, 80% at 10 | 100% (−2.2) |"), "{md}");
        assert!(md.contains("| r-awac-l1-1000 | AWAC (on SAC), rlfd.awac_lambda=1.0 | 1000 | 0, 1 | 99.0 ± 0.0% | -2.00 | 99% at 10, 99% at 10 | – |"), "{md}");
        let without = render(Path::new("ledger.jsonl"), &records, &[], None).expect("render");
        assert!(without.contains("| AWAC (on SAC) | – · paper 99.2% | 20.0 ± 0.0% (3) · paper 100% |"), "{without}");
        let args = ReportArgs { ledger: dir.path().join("l.jsonl"), results: dir.path().join("R.md"), plots: dir.path().join("p"), print: true, table_plan: dir.path().join("missing.toml") };
        std::fs::write(&args.ledger, serde_json::to_string(&records[0]).expect("json") + "\n").expect("ledger");
        let err = run(args).expect_err("a missing plan named on the command line");
        assert!(matches!(&err, Failure::Usage(e) if format!("{e:#}").contains("missing.toml")), "{err:?}");
    }

    #[test]
    fn agents_from_configs() {
        let a = Agent::from_config("algo = \"td3\"\npreset = \"reference\"\n[awet]\nenabled = true\nadvantage = \"none\"\nearly_termination = false\nclip = true\n[demos]\ncount = 20\n").expect("agent");
        assert_eq!(a.label(), "AWET-TD3 (reference), no_AA, no_ET, 20 demos");
        assert_eq!(a.paper("pusher"), None, "the paper ran no_AA with no_ET, and 20 demos, but not the three together");
        let no_aa_no_et = Agent::from_config("algo = \"td3\"\npreset = \"paper\"\n[awet]\nenabled = true\nadvantage = \"none\"\nearly_termination = false\n").expect("agent");
        assert_eq!(no_aa_no_et.paper("fetch_reach"), Some("48.0% (Table IV)"));
        assert_eq!(no_aa_no_et.paper("nope"), None);
        let q_norm = Agent::from_config("algo = \"td3\"\npreset = \"paper\"\n[awet]\nenabled = true\nq_norm = \"mean_abs\"\n").expect("agent");
        assert_eq!((q_norm.label().as_str(), q_norm.paper("pendulum")), ("AWET-TD3 (paper, Q / mean |Q|)", Some("100% (−130.8)")));
        let demos = Agent::from_config("algo = \"td3\"\npreset = \"paper\"\n[demos]\ncount = 40\n").expect("agent");
        assert_eq!((demos.paper("pusher"), demos.paper("reacher")), (Some("64.3% (Table II)"), None));
        let ddpg = Agent::from_config("algo = \"ddpg\"\npreset = \"paper\"\n").expect("agent");
        assert_eq!((ddpg.label().as_str(), ddpg.paper("fetch_reach"), ddpg.paper("pendulum")), ("AWET-DDPG (paper)", Some("84% (Table V)"), None));
        let b = Agent::from_config("algo = \"sac\"\npreset = \"paper\"\n[awet]\nenabled = false\n").expect("agent");
        assert_eq!((b.label().as_str(), b.paper("reacher")), ("SAC", Some("32.4±4.4% (−7.3)")));
        let c = Agent::from_config("algo = \"ddpg\"\npreset = \"paper\"\n[awet]\nenabled = false\n[rlfd]\nmethod = \"ddpgfd\"\n").expect("agent");
        assert_eq!((c.label().as_str(), c.paper("pusher")), ("DDPGfD (on DDPG)", Some("47.8±13.4% (−14.0)")));
    }

    #[test]
    fn splice_replaces_only_the_block() {
        let page = format!("# R\n\nhand\n\n{BEGIN}\nold\n{END}\n\nafter\n");
        let out = splice(&page, "new\n").expect("splice");
        assert!(out.contains("hand") && out.contains("after") && out.contains("new") && !out.contains("old"));
        assert_eq!(splice(&out, "newer").expect("again").matches(BEGIN).count(), 1);
        assert!(splice("# R\n", "x").expect("append").ends_with(&format!("x\n{END}\n")));
        assert!(splice(&format!("{END}\n{BEGIN}"), "x").is_err());
        assert_eq!(link(Path::new("docs"), Path::new("docs/plots")), "plots");
        assert_eq!(link(Path::new("docs"), Path::new("out/plots")), "../out/plots");
    }
}
