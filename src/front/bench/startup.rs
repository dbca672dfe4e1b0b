//! `inteliplan bench startup`: how soon a chat started afresh answers its first request.
//!
//! Each start is a new `inteliplan chat` process (this same binary) with the request on its
//! standard input, as `printf 'bring me the apple\n' | inteliplan chat` runs it; the clock runs
//! from the spawn to the end of the `<robot>:` line (the answer with its plan), and to the
//! process's exit. All starts use one fresh cache folder (`INTELIPLAN_CACHE`), so the user's own
//! cache is neither read nor changed:
//! - the first-ever start, with the folder empty (the reachability graph and the prompt are both
//!   made now);
//! - then `starts` starts with the prompt's saved state (the case the issue is about);
//! - then, the same-run anchor, `starts` starts with the saved prompt state switched off
//!   (`INTELIPLAN_PROMPT_CACHE=off`) and the graph still cached: what the saved state saves.

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{Context, bail};
use serde::Serialize;

use super::median;

pub struct StartupBenchArgs<'a> {
    /// Arguments for `chat` besides `--no-record` (the model options).
    pub chat_args: Vec<String>,
    pub line: &'a str,
    pub starts: usize,
    pub json: bool,
}

/// One start, in seconds from the spawn.
#[derive(Debug, Clone, Serialize)]
struct Start {
    /// The REPL's banner (model loaded, graph ready).
    banner_s: f64,
    /// The end of the first `<robot>:` line.
    answer_s: f64,
    exit_s: f64,
    /// The `prompt:` line the chat printed (warming up, or from the cache).
    prompt_line: String,
    answer: String,
}

#[derive(Debug, Serialize)]
struct Series {
    name: &'static str,
    starts: Vec<Start>,
    answer_median_s: f64,
    answer_min_s: f64,
    answer_max_s: f64,
    exit_median_s: f64,
}

impl Series {
    fn new(name: &'static str, starts: Vec<Start>) -> Series {
        let answers: Vec<f64> = starts.iter().map(|s| s.answer_s).collect();
        let exits: Vec<f64> = starts.iter().map(|s| s.exit_s).collect();
        Series {
            name,
            answer_median_s: median(&answers),
            answer_min_s: answers.iter().copied().fold(f64::INFINITY, f64::min),
            answer_max_s: answers.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            exit_median_s: median(&exits),
            starts,
        }
    }
}

#[derive(Debug, Serialize)]
struct Report {
    line: String,
    series: Vec<Series>,
    /// Median time to the answer with the saved state over the anchor's (same run).
    ratio_to_anchor: f64,
}

/// Starts `exe chat` once with `cache` as the cache folder and times it.
fn start_once(
    exe: &Path,
    args: &StartupBenchArgs<'_>,
    cache: &Path,
    prompt_cache: bool,
) -> anyhow::Result<Start> {
    let mut cmd = Command::new(exe);
    cmd.arg("chat")
        .arg("--no-record")
        .args(&args.chat_args)
        .env("INTELIPLAN_CACHE", cache)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::null());
    if prompt_cache {
        cmd.env_remove("INTELIPLAN_PROMPT_CACHE");
    } else {
        cmd.env("INTELIPLAN_PROMPT_CACHE", "off");
    }
    let t0 = Instant::now();
    let mut child = cmd
        .spawn()
        .with_context(|| format!("starting {}", exe.display()))?;
    {
        let mut stdin = child.stdin.take().context("no stdin")?;
        writeln!(stdin, "{}", args.line)?;
    }
    let stdout = child.stdout.take().context("no stdout")?;
    let (mut banner_s, mut answer_s) = (None, None);
    let (mut prompt_line, mut answer) = (String::new(), String::new());
    let mut tail = Vec::new();
    for line in BufReader::new(stdout).lines() {
        let line = line?;
        let now = t0.elapsed().as_secs_f64();
        if line.starts_with("prompt:") && prompt_line.is_empty() {
            prompt_line = line.clone();
        }
        if banner_s.is_none() && line.starts_with("inteliplan — ") {
            banner_s = Some(now);
        }
        // The answer streams after the echoed request on the same line ("you> …<robot>: …").
        if answer_s.is_none()
            && let Some(at) = line.find("<robot>:")
        {
            answer_s = Some(now);
            answer = line[at + "<robot>:".len()..].trim().to_string();
        }
        tail.push(line);
        if tail.len() > 8 {
            tail.remove(0);
        }
    }
    let status = child.wait()?;
    let exit_s = t0.elapsed().as_secs_f64();
    match (banner_s, answer_s) {
        (Some(banner_s), Some(answer_s)) if status.success() => Ok(Start {
            banner_s,
            answer_s,
            exit_s,
            prompt_line,
            answer,
        }),
        _ => bail!(
            "the chat {status} without answering; its last lines:\n{}",
            tail.join("\n")
        ),
    }
}

/// Runs the benchmark and prints its table (or JSON).
pub fn startup(args: &StartupBenchArgs<'_>) -> anyhow::Result<()> {
    if args.starts == 0 {
        bail!("--starts must be at least 1");
    }
    let exe = std::env::current_exe().context("finding this program's path")?;
    let cache = tempfile::Builder::new()
        .prefix("inteliplan-startup-")
        .tempdir()
        .context("making a cache folder for the benchmark")?;
    let first = start_once(&exe, args, cache.path(), true)?;
    let mut cached = Vec::new();
    for _ in 0..args.starts {
        cached.push(start_once(&exe, args, cache.path(), true)?);
    }
    let mut anchor = Vec::new();
    for _ in 0..args.starts {
        anchor.push(start_once(&exe, args, cache.path(), false)?);
    }
    let series = vec![
        Series::new("first-ever start (empty cache folder)", vec![first]),
        Series::new("saved prompt state", cached),
        Series::new("anchor: prompt evaluated at start", anchor),
    ];
    let report = Report {
        line: args.line.to_string(),
        ratio_to_anchor: series[1].answer_median_s / series[2].answer_median_s,
        series,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "bench startup: `printf '{}\\n' | inteliplan chat`, seconds from the spawn",
        report.line
    );
    println!(
        "{:<40} {:>7} {:>15} {:>15} {:>8}",
        "", "starts", "answer median", "answer min–max", "exit"
    );
    for s in &report.series {
        println!(
            "{:<40} {:>7} {:>15.2} {:>7.2}–{:<7.2} {:>8.2}",
            s.name,
            s.starts.len(),
            s.answer_median_s,
            s.answer_min_s,
            s.answer_max_s,
            s.exit_median_s
        );
    }
    println!(
        "saved state / anchor (median time to the answer, same run): {:.2}",
        report.ratio_to_anchor
    );
    let first = &report.series[0].starts[0];
    println!("first-ever start said: {}", first.prompt_line);
    if let Some(s) = report.series[1].starts.first() {
        println!("later starts said:     {}", s.prompt_line);
        println!("answer: {}", s.answer);
    }
    Ok(())
}
