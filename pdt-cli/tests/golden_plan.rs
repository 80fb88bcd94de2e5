//! smoke.toml plans the jobs it planned when jobs were command lines: golden/smoke-plan.json
//! holds that planner's jobs (ids, dependencies, cells, `pdt` arguments) and the config files
//! they read. Each old command line, parsed by today's CLI into its typed job, must be the job
//! the typed planner makes: flag for flag, setting for setting.

use std::path::{Path, PathBuf};

use pdt_job::{Job, Quiet};
use pdt_lab::experiment::{Cell, Experiment, Node};
use serde::Deserialize;

#[derive(Deserialize)]
struct Golden {
    configs: std::collections::BTreeMap<String, String>,
    jobs: Vec<OldJob>,
}

#[derive(Deserialize)]
struct OldJob {
    id: String,
    deps: Vec<String>,
    args: Vec<String>,
    cell: Option<Cell>,
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .canonicalize()
        .unwrap()
}

/// Where a job's run is resumed is the executor's business; the command lines never said.
fn without_resume(mut job: Job) -> Job {
    match &mut job {
        Job::Pretrain(t) | Job::Finetune(t) | Job::Dt(t) | Job::Bc(t) => t.output.resume = false,
        Job::Cql(r) | Job::CqlBc(r) => r.output.resume = false,
        Job::Build(_) | Job::Eval(_) => {}
    }
    job
}

#[test]
fn smoke_plans_the_jobs_the_command_line_planner_planned() {
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/smoke-plan.json"),
    )
    .unwrap();
    let golden: Golden = serde_json::from_str(&text).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("smoke");
    std::fs::create_dir_all(&root).unwrap();
    for (name, body) in &golden.configs {
        std::fs::write(root.join(name), body).unwrap();
    }
    let repo = repo();
    let x = Experiment::load(&repo.join("experiments/smoke.toml")).unwrap();
    let plan = x.plan(&root, 1).unwrap();
    // The golden plan predates kitchen in smoke.toml: its jobs come first, in its order, and
    // kitchen's follow.
    let ids: Vec<&str> = plan.jobs.iter().map(|n| n.id.as_str()).collect();
    let old_ids: Vec<&str> = golden.jobs.iter().map(|j| j.id.as_str()).collect();
    assert_eq!(
        ids[..old_ids.len().min(ids.len())],
        old_ids[..],
        "the same jobs, in the same order"
    );
    assert!(
        ids[old_ids.len()..]
            .iter()
            .all(|id| id.contains("kitchen-partial")),
        "{ids:?}"
    );
    // The old command lines of fine-tuning read their pre-trained checkpoints: make them.
    for node in plan
        .jobs
        .iter()
        .filter(|n| matches!(n.job, Job::Pretrain(_)) && old_ids.contains(&n.id.as_str()))
    {
        pdt_job::execute(&node.job.under(&root), &Quiet).unwrap();
    }
    let by_id = |id: &str| -> &Node { plan.jobs.iter().find(|n| n.id == id).unwrap() };
    for old in &golden.jobs {
        let node = by_id(&old.id);
        assert_eq!(node.deps, old.deps, "{}", old.id);
        assert_eq!(node.cell, old.cell, "{}", old.id);
        let argv = std::iter::once("pdt".to_string()).chain(old.args.iter().map(|a| {
            a.replace("{root}", &root.display().to_string())
                .replace("{repo}", &repo.display().to_string())
        }));
        let parsed = pdt_cli::job_of(argv).unwrap_or_else(|e| panic!("{}: {e:#}", old.id));
        let planned = node.job.under(&root);
        // A later run of the experiment continues every training job where a stop left it.
        let resumes = match &planned {
            Job::Pretrain(t) | Job::Finetune(t) | Job::Dt(t) | Job::Bc(t) => t.output.resume,
            Job::Cql(r) | Job::CqlBc(r) => r.output.resume,
            Job::Build(_) | Job::Eval(_) => true,
        };
        assert!(resumes, "{}", old.id);
        assert_eq!(
            without_resume(parsed),
            without_resume(planned),
            "{}: the command line's job and the typed planner's differ",
            old.id
        );
    }
}
