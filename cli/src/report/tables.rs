//! The paper's Tables I–V as the paper lays them out: our cell beside the paper's, each table's
//! paired Wilcoxon tests against full AWET, and the order of the means.
//!
//! Table I (the agents on the four tasks) is drawn once per budget our runs of its agents used:
//! the paper has it at 2000 episodes only, and our plans run it at 300 to 2000.
//!
//! A cell is the setting of its task, base and ablation switches at the table's budget (the
//! plan's 1000 episodes for Tables II–IV; for Table V, per task, the budget its other bases ran
//! at). Where two settings fit one cell (Table III's "none" is Table IV's "no A_A"), the one
//! with more seeds is shown; for the baselines, the setting of Table I's plan
//! (`deploy/plans/rlfd-table.toml`) comes first, its tuning overrides and all. Pendulum's `awet.q_norm` is its config's default, not an
//! ablation: it does not keep a setting out of a cell.

use std::fmt::Write as _;

use super::{mean_std, wilcoxon, Group};

/// The budget of Tables II–IV in `deploy/plans/ablations.toml` (half the paper's 2000).
const ABLATION_BUDGET: u64 = 1000;

/// One cell's agent: its task, base, AWET or the baseline without it (`none`, `ddpgfd`,
/// `awac`), its switches, and the paper's success (%).
#[derive(Clone, Copy)]
struct Cell {
    task: &'static str,
    algo: &'static str,
    awet: bool,
    rlfd: &'static str,
    ablations: &'static [&'static str],
    paper: f64,
}

/// A table: its rows (label, cells in column order) under its column labels.
struct Table {
    title: &'static str,
    corner: &'static str,
    columns: &'static [&'static str],
    rows: Vec<(&'static str, Vec<Cell>)>,
    /// Table V: each task at the budget its other bases ran at, not the plan's.
    budget_per_task: bool,
}

/// AWET on `algo` with `ablations`.
const fn cell(task: &'static str, algo: &'static str, ablations: &'static [&'static str], paper: f64) -> Cell {
    Cell { task, algo, awet: true, rlfd: "none", ablations, paper }
}

/// `algo` without AWET: from scratch (`rlfd` = `none`) or an RLfD baseline.
const fn baseline(task: &'static str, algo: &'static str, rlfd: &'static str, paper: f64) -> Cell {
    Cell { task, algo, awet: false, rlfd, ablations: AWET, paper }
}

/// Table I's columns (the paper's order) and the agents of its rows we have, with the paper's
/// cells (spec §8). The paper's PPO and DAPG rows are not built here.
const TASK_COLUMNS: [(&str, &str); 4] = [("pendulum", "Pendulum"), ("reacher", "Reacher"), ("pusher", "Pusher"), ("fetch_reach", "FetchReach")];

fn table_one() -> Vec<(&'static str, Vec<Cell>)> {
    let row = |label, algo, awet: bool, rlfd, paper: [f64; 4]| {
        let cells = TASK_COLUMNS.iter().zip(paper).map(|(&(task, _), p)| if awet { cell(task, algo, AWET, p) } else { baseline(task, algo, rlfd, p) }).collect();
        (label, cells)
    };
    vec![
        row("DDPG", "ddpg", false, "none", [88.6, 91.8, 0.0, 0.0]),
        row("TD3", "td3", false, "none", [78.8, 82.8, 0.2, 0.0]),
        row("SAC", "sac", false, "none", [79.4, 32.4, 0.0, 0.0]),
        row("DDPGfD (on DDPG)", "ddpg", false, "ddpgfd", [92.4, 92.5, 47.8, 5.5]),
        row("AWAC (on SAC)", "sac", false, "awac", [99.2, 100.0, 71.6, 65.6]),
        row("AWET-TD3", "td3", true, "none", [100.0, 100.0, 85.0, 88.0]),
    ]
}

const AWET: &[&str] = &[];
const NO_AA: &[&str] = &["no_AA"];
const NO_ET: &[&str] = &["no_ET"];
const NEITHER: &[&str] = &["no_AA", "no_ET"];

/// The paper's Tables II–V (spec §8).
fn tables() -> Vec<Table> {
    let p = "pusher";
    let iv = |task, v: [f64; 4]| vec![cell(task, "td3", AWET, v[0]), cell(task, "td3", NO_AA, v[1]), cell(task, "td3", NO_ET, v[2]), cell(task, "td3", NEITHER, v[3])];
    vec![
        Table {
            title: "Table II: Pusher, number of demonstrations",
            corner: "demos",
            columns: &["20", "40", "60", "80", "100"],
            rows: vec![(
                "Pusher",
                vec![
                    cell(p, "td3", &["20 demos"], 50.7),
                    cell(p, "td3", &["40 demos"], 64.3),
                    cell(p, "td3", &["60 demos"], 68.1),
                    cell(p, "td3", &["80 demos"], 69.6),
                    cell(p, "td3", AWET, 85.0),
                ],
            )],
            budget_per_task: false,
        },
        Table {
            title: "Table III: Pusher, the form of A_A and C_clip",
            corner: "A_A",
            columns: &["none", "loss ratio", "softmax", "eq. 7", "eq. 7 without C_clip"],
            rows: vec![(
                "Pusher",
                vec![
                    cell(p, "td3", NO_AA, 70.8),
                    cell(p, "td3", &["A_A = loss_ratio"], 64.9),
                    cell(p, "td3", &["A_A = softmax"], 55.4),
                    cell(p, "td3", AWET, 85.0),
                    cell(p, "td3", &["no C_clip"], 70.2),
                ],
            )],
            budget_per_task: false,
        },
        Table {
            title: "Table IV: AWET's parts on every task",
            corner: "task",
            columns: &["AWET", "no A_A", "no ET", "no A_A, no ET"],
            rows: vec![
                ("Pendulum", iv("pendulum", [100.0, 99.7, 100.0, 99.7])),
                ("Reacher", iv("reacher", [100.0, 96.9, 97.5, 99.0])),
                ("Pusher", iv("pusher", [85.0, 72.1, 64.2, 45.0])),
                ("FetchReach", iv("fetch_reach", [88.0, 61.2, 47.8, 48.0])),
            ],
            budget_per_task: false,
        },
        Table {
            title: "Table V: AWET on other bases",
            corner: "base",
            columns: &["Pusher", "FetchReach"],
            rows: vec![
                ("DDPG", vec![cell(p, "ddpg", AWET, 82.0), cell("fetch_reach", "ddpg", AWET, 84.0)]),
                ("TD3", vec![cell(p, "td3", AWET, 85.0), cell("fetch_reach", "td3", AWET, 88.0)]),
                ("SAC", vec![cell(p, "sac", AWET, 80.0), cell("fetch_reach", "sac", AWET, 80.0)]),
            ],
            budget_per_task: true,
        },
    ]
}

/// Whether `g` is `c`'s agent: the same switches, or, for a baseline without AWET, a setting of
/// Table I's plan (whose overrides tune the baseline, not ablate it).
fn fits(g: &Group<'_>, c: &Cell) -> bool {
    g.task == c.task
        && !g.runs.is_empty()
        && g.agent.as_ref().is_some_and(|a| {
            a.awet == c.awet
                && a.algo == c.algo
                && (c.awet || a.rlfd == c.rlfd)
                && (a.ablations.iter().map(String::as_str).eq(c.ablations.iter().copied()) || (!c.awet && g.in_plan))
        })
}

/// The setting of a cell at `budget`: Table I's plan's where it has one, else the one with the
/// most seeds where several fit.
fn find<'g, 'a>(gs: &'g [Group<'a>], c: &Cell, budget: u64) -> Option<&'g Group<'a>> {
    gs.iter().filter(|g| g.episodes == budget && fits(g, c)).max_by_key(|g| (g.in_plan, g.runs.len()))
}

/// Table V's budget for `task`: the largest its other bases (DDPG, SAC) ran at.
fn bases_budget(gs: &[Group<'_>], task: &'static str) -> u64 {
    gs.iter().filter(|g| ["ddpg", "sac"].iter().any(|b| fits(g, &cell(task, b, AWET, 0.0)))).map(|g| g.episodes).max().unwrap_or(ABLATION_BUDGET)
}

/// `g`'s paired Wilcoxon test against full AWET-TD3 of its task at `budget`, as a clause
/// naming `name`; none for AWET-TD3 itself, or without a shared seed.
fn against_awet(gs: &[Group<'_>], g: &Group<'_>, task: &'static str, budget: u64, name: &str) -> Option<String> {
    let full = find(gs, &cell(task, "td3", AWET, 0.0), budget)?;
    if std::ptr::eq(g, full) {
        return None;
    }
    let d = paired(g, full);
    let (w, p, _) = wilcoxon(&d).filter(|_| !d.is_empty())?;
    Some(format!("{name}: {:+.1} points over {} seeds, W+ = {w}, p = {p:.3}", mean_std(&d).0, d.len()))
}

/// Table I once per budget at which any of its cells has a setting.
fn render_table_one(md: &mut String, gs: &[Group<'_>]) {
    let rows = table_one();
    let mut budgets: Vec<u64> = gs.iter().filter(|g| rows.iter().flat_map(|(_, cells)| cells).any(|c| fits(g, c))).map(|g| g.episodes).collect();
    budgets.sort_unstable();
    budgets.dedup();
    let _ = writeln!(md, "\n### Table I as the paper lays it out\n");
    let _ = writeln!(
        md,
        "One table per budget our runs of Table I's agents used; each cell: our success, mean ± sample std over seeds (seed count \
         in brackets), then the paper's at 2000 episodes (10 runs). Rows without a run at a budget are left out; the paper's PPO \
         and DAPG rows are not built here. DDPGfD's and AWAC's cells are the settings of Table I's plan (`awet report --table-plan`, \
         by default deploy/plans/rlfd-table.toml) where it has them, their overrides named in the table of every setting above. Under each table: every cell's paired Wilcoxon test against AWET-TD3 of its task \
         at that budget (exact two-sided p over the seeds both ran; with n seeds p cannot go below 2/2ⁿ: 0.25 for 3, 0.002 for 10).\n"
    );
    if budgets.is_empty() {
        let _ = writeln!(md, "No run of Table I's agents is in the ledger yet.");
    }
    for budget in budgets {
        let found: Vec<Vec<Option<&Group<'_>>>> = rows.iter().map(|(_, cells)| cells.iter().map(|c| find(gs, c, budget)).collect()).collect();
        let _ = writeln!(md, "**Table I at {budget} episodes**\n");
        let _ = writeln!(md, "| agent | {} |", TASK_COLUMNS.map(|(_, c)| c).join(" | "));
        let _ = writeln!(md, "|---|---|---|---|---|");
        let mut tests = Vec::new();
        for ((label, cells), found) in rows.iter().zip(&found).filter(|(_, f)| f.iter().any(Option::is_some)) {
            let shown: Vec<String> = cells.iter().zip(found).map(|(c, g)| format!("{} · paper {}%", g.map_or("–".to_owned(), ours), c.paper)).collect();
            let _ = writeln!(md, "| {label} | {} |", shown.join(" | "));
            for ((c, g), (_, col)) in cells.iter().zip(found).zip(TASK_COLUMNS) {
                tests.extend(g.and_then(|g| against_awet(gs, g, c.task, budget, &format!("{label}, {col}"))));
            }
        }
        let _ = writeln!(md);
        if !tests.is_empty() {
            let _ = writeln!(md, "Against AWET-TD3: {}.\n", tests.join("; "));
        }
    }
}

/// `16.3 ± 13.2% (3)`: mean ± sample std over seeds, the seed count in brackets.
fn ours(g: &Group<'_>) -> String {
    let s = g.success();
    let (m, sd) = mean_std(&s);
    format!("{m:.1} ± {sd:.1}% ({})", s.len())
}

/// Differences (points) of `g` minus `reference` over the seeds both ran.
fn paired(g: &Group<'_>, reference: &Group<'_>) -> Vec<f64> {
    g.runs.iter().filter_map(|r| reference.runs.iter().find(|x| x.seed == r.seed).map(|x| 100.0 * (r.success_rate - x.success_rate))).collect()
}

/// The tables, after the report's flat table of every setting.
pub(super) fn render(md: &mut String, gs: &[Group<'_>]) {
    render_table_one(md, gs);
    let _ = writeln!(md, "\n### The ablation tables as the paper lays them out\n");
    let _ = writeln!(
        md,
        "Each cell: our success, mean ± sample std over seeds (seed count in brackets), then the paper's (2000 episodes, 10 runs). \
         Ours are at {ABLATION_BUDGET} kept episodes unless the table says otherwise. Under each table: every cell's paired \
         Wilcoxon test against full AWET-TD3 of its task and budget (exact two-sided p over the seeds both ran; 3 seeds cannot go \
         below p = 0.25), and each row's cells ordered by mean, ours beside the paper's.\n"
    );
    for t in tables() {
        let budget = |task: &'static str| if t.budget_per_task { bases_budget(gs, task) } else { ABLATION_BUDGET };
        if t.budget_per_task {
            let per: Vec<String> = t.rows[0].1.iter().map(|c| format!("{} at {}", c.task, budget(c.task))).collect();
            let _ = writeln!(md, "**{}** (episodes per task: {})\n", t.title, per.join(", "));
        } else {
            let _ = writeln!(md, "**{}**\n", t.title);
        }
        let _ = writeln!(md, "| {} | {} |", t.corner, t.columns.join(" | "));
        let _ = writeln!(md, "|---|{}", "---|".repeat(t.columns.len()));
        let mut tests = Vec::new();
        let found: Vec<Vec<Option<&Group<'_>>>> = t.rows.iter().map(|(_, cells)| cells.iter().map(|c| find(gs, c, budget(c.task))).collect()).collect();
        for ((label, cells), found) in t.rows.iter().zip(&found) {
            let shown: Vec<String> = cells.iter().zip(found).map(|(c, g)| format!("{} · paper {}%", g.map_or("–".to_owned(), ours), c.paper)).collect();
            let _ = writeln!(md, "| {label} | {} |", shown.join(" | "));
            for ((c, g), col) in cells.iter().zip(found).zip(t.columns) {
                let name = if t.rows.len() > 1 && t.columns.len() > 1 { format!("{label}, {col}") } else if t.rows.len() > 1 { label.to_string() } else { col.to_string() };
                tests.extend(g.and_then(|g| against_awet(gs, g, c.task, budget(c.task), &name)));
            }
        }
        // The cells compared with each other: a row's (one task's variants), or for Table V a
        // column's (one task's bases).
        let lines: Vec<(&str, Vec<Ranked<'_, '_>>)> = if t.budget_per_task {
            (0..t.columns.len()).map(|j| (t.columns[j], t.rows.iter().zip(&found).map(|((l, cells), f)| (*l, &cells[j], f[j])).collect())).collect()
        } else {
            t.rows.iter().zip(&found).map(|((l, cells), f)| (*l, t.columns.iter().zip(cells).zip(f).map(|((c, x), g)| (*c, x, *g)).collect())).collect()
        };
        let mut orders = Vec::new();
        for (label, line) in lines {
            let mut ranked: Vec<(&str, f64)> = line.iter().filter_map(|(name, _, g)| g.map(|g| (*name, mean_std(&g.success()).0))).collect();
            if ranked.len() < line.len() {
                continue;
            }
            ranked.sort_by(|a, b| b.1.total_cmp(&a.1));
            let mut paper: Vec<(&str, f64)> = line.iter().map(|(name, c, _)| (*name, c.paper)).collect();
            paper.sort_by(|a, b| b.1.total_cmp(&a.1));
            orders.push(format!("{label}: ours {}; paper {}", by_mean(&ranked), by_mean(&paper)));
        }
        let _ = writeln!(md);
        if !tests.is_empty() {
            let _ = writeln!(md, "Against full AWET: {}.\n", tests.join("; "));
        }
        if !orders.is_empty() {
            let _ = writeln!(md, "By mean: {}.\n", orders.join(". "));
        }
    }
}

/// A cell to order by mean: its name, the paper's cell and our setting if there is one.
type Ranked<'t, 'g> = (&'t str, &'t Cell, Option<&'g Group<'g>>);

/// `a (85.0) > b (70.8) = c (70.8)`: names with their means, highest first.
fn by_mean(v: &[(&str, f64)]) -> String {
    v.iter().enumerate().fold(String::new(), |mut s, (i, (c, m))| {
        if i > 0 {
            s.push_str(if format!("{m:.1}") == format!("{:.1}", v[i - 1].1) { " = " } else { " > " });
        }
        let _ = write!(s, "{c} ({m:.1})");
        s
    })
}
