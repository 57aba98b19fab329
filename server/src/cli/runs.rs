//! `stageact runs`: the recorded runs from the command line — list with filters, show one, print
//! the paper's Tables I/II as Markdown, build a reference trajectory from demonstration runs.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};

use crate::http::runs::{select, tables};
use crate::record::metrics::Reference;
use crate::record::store::{RunFilter, RunStore, parse_id};

/// Where the runs are and which ones.
#[derive(Debug, Args)]
pub struct Selection {
    /// The data directory (default: $STAGEACT_DATA_DIR, else ./stageact-data).
    #[arg(long, value_name = "DIR", global = true)]
    pub data_dir: Option<PathBuf>,
    /// Only runs whose model path, name or hash prefix contains this.
    #[arg(long)]
    pub model: Option<String>,
    /// Only runs with this result: success, failed, aborted, faulted, interrupted, unmarked.
    #[arg(long)]
    pub outcome: Option<String>,
    /// Only runs started on or after this date (RFC 3339 prefix, e.g. 2026-12-13).
    #[arg(long)]
    pub since: Option<String>,
    /// Only runs started before this date.
    #[arg(long)]
    pub until: Option<String>,
    /// Only runs with this tag.
    #[arg(long)]
    pub tag: Option<String>,
}

impl Selection {
    fn filter(&self) -> RunFilter {
        RunFilter {
            model: self.model.clone(),
            outcome: self.outcome.clone(),
            since: self.since.clone(),
            until: self.until.clone(),
            tag: self.tag.clone(),
        }
    }

    fn store(&self) -> anyhow::Result<RunStore> {
        let dir = super::serve::data_dir(self.data_dir.as_deref());
        anyhow::ensure!(dir.join("runs").is_dir(), "no runs under {} (give --data-dir)", dir.display());
        RunStore::open(&dir).with_context(|| format!("opening {}", dir.display()))
    }
}

/// `stageact runs …`.
#[derive(Debug, Subcommand)]
pub enum RunsCommand {
    /// List runs, newest first.
    List {
        /// Which runs.
        #[command(flatten)]
        sel: Selection,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Show one run's summary (JSON).
    Show {
        /// The run id.
        id: String,
        /// Which data directory.
        #[command(flatten)]
        sel: Selection,
    },
    /// Print the paper's Tables I and II (Markdown) over the selected runs.
    Table {
        /// Comma-separated run ids (default: every run the filters pass).
        #[arg(long)]
        runs: Option<String>,
        /// Rows: model (default), stage_source, all.
        #[arg(long, default_value = "model")]
        group: String,
        /// Which runs.
        #[command(flatten)]
        sel: Selection,
        /// Print JSON instead of Markdown.
        #[arg(long)]
        json: bool,
    },
    /// Build a reference trajectory (the time-normalised mean of demonstration runs) for the
    /// E_upper/E_root metrics; give it to `serve --reference`.
    Reference {
        /// The demonstration runs, comma-separated ids.
        #[arg(long)]
        runs: String,
        /// Samples over normalised time.
        #[arg(long, default_value_t = 200)]
        samples: usize,
        /// Where to write the JSON.
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
        /// Which data directory.
        #[command(flatten)]
        sel: Selection,
    },
}

/// Runs a `runs` subcommand.
pub fn run(cmd: &RunsCommand) -> anyhow::Result<()> {
    match cmd {
        RunsCommand::List { sel, json } => {
            let store = sel.store()?;
            let (runs, problems) = store.list(&sel.filter())?;
            if *json {
                println!("{}", serde_json::to_string_pretty(&runs)?);
            } else {
                println!("| id | started | model | source | result | time (s) | stages | status |");
                println!("| ---: | --- | --- | --- | --- | ---: | --- | --- |");
                for s in &runs {
                    let stages = s.metrics.as_ref().map_or(String::new(), |m| {
                        crate::stage::Stage::ALL
                            .iter()
                            .zip(m.stages.iter())
                            .filter(|(_, r)| r.entered)
                            .map(|(st, r)| format!("{}{}", st.name(), if r.succeeded { "✓" } else { "✗" }))
                            .collect::<Vec<_>>()
                            .join(" ")
                    });
                    println!(
                        "| {} | {} | {} | {:?} | {} | {} | {} | {:?} |",
                        s.id,
                        s.started_at,
                        s.model.name,
                        s.stage_source,
                        s.outcome_word(),
                        s.duration_s.map_or("—".into(), |d| format!("{d:.1}")),
                        stages,
                        s.status
                    );
                }
            }
            for p in problems {
                eprintln!("warning: {p}");
            }
            Ok(())
        }
        RunsCommand::Show { id, sel } => {
            let store = sel.store()?;
            let s = store.summary(parse_id(id)?)?;
            println!("{}", serde_json::to_string_pretty(&s)?);
            Ok(())
        }
        RunsCommand::Table { runs, group, sel, json } => {
            let store = sel.store()?;
            let selected = select(&store, runs.as_deref(), &sel.filter()).map_err(|e| anyhow::anyhow!("{e}"))?;
            anyhow::ensure!(!selected.is_empty(), "no runs selected");
            let t = tables(&selected, group).map_err(anyhow::Error::msg)?;
            if *json {
                println!("{}", serde_json::to_string_pretty(&t)?);
            } else {
                println!("{}", t["markdown"].as_str().unwrap_or_default());
            }
            Ok(())
        }
        RunsCommand::Reference { runs, samples, out, sel } => {
            let store = sel.store()?;
            let mut datas = Vec::new();
            let mut names = None;
            for id in runs.split(',') {
                let id = parse_id(id.trim())?;
                let s = store.summary(id)?;
                if let Some(n) = &names
                    && n != &s.model.state_names
                {
                    anyhow::bail!("run {id}: its model's state names differ from the first run's");
                }
                names.get_or_insert(s.model.state_names.clone());
                datas.push(store.data(id)?);
            }
            let demos: Vec<&[crate::record::metrics::Sample]> = datas.iter().map(|d| d.samples()).collect();
            let r = Reference::mean_of(&demos, names.unwrap_or_default(), *samples)?;
            r.save(out)?;
            println!("wrote {} ({} demonstrations, {} samples)", out.display(), r.demonstrations, r.samples);
            Ok(())
        }
    }
}
