//! The sbatch scripts of a plan: `extract.sbatch`, `task.sbatch`, `merge.sbatch` and
//! `submit.sh`, which submits them with their dependencies.

use std::path::{Path, PathBuf};

use crate::{Plan, SlurmError};

/// `s` as one single-quoted shell word.
fn quote(s: &Path) -> String {
    format!("'{}'", s.display().to_string().replace('\'', r"'\''"))
}

fn header(plan: &Plan, job: &str, time: &str) -> String {
    let r = &plan.resources;
    let mut h = format!(
        "#!/usr/bin/env bash\n#SBATCH --job-name=curio-{job}\n#SBATCH --time={time}\n#SBATCH --mem={}\n#SBATCH --cpus-per-task={}\n",
        r.mem, r.cpus_per_task
    );
    if let Some(p) = &r.partition {
        h.push_str(&format!("#SBATCH --partition={p}\n"));
    }
    h.push_str("set -euo pipefail\n");
    h.push_str(&format!(
        "export RAYON_NUM_THREADS=\"${{SLURM_CPUS_PER_TASK:-{}}}\"\n",
        r.cpus_per_task
    ));
    h
}

fn write(path: &Path, text: &str) -> Result<(), SlurmError> {
    curio_eval::write_atomic(path, text.as_bytes())?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o755)).map_err(|e| {
            SlurmError::Plan {
                path: path.to_path_buf(),
                message: e.to_string(),
            }
        })?;
    }
    Ok(())
}

/// Write the scripts of `plan` into its folder; returns `submit.sh`.
pub(crate) fn write_scripts(plan: &Plan) -> Result<PathBuf, SlurmError> {
    let (dir, curio) = (quote(&plan.dir), quote(&plan.curio));
    let r = &plan.resources;
    let extract = format!(
        "{}# Extracts (or checks) the features of every cell once, into the cache.\nexec {curio} slurm extract {dir}\n",
        header(plan, "extract", &r.extract_time)
    );
    let task = format!(
        "{}# One array task: up to {} runs of plan.json, each written atomically under runs/.\nexec {curio} slurm task {dir} \"$SLURM_ARRAY_TASK_ID\"\n",
        header(plan, "runs", &r.time),
        r.runs_per_task
    );
    let merge = format!(
        "{}# Writes results, report, figures (and the sweep table); lists missing runs and their logs.\nexec {curio} slurm merge {dir}\n",
        header(plan, "merge", &r.time)
    );
    write(&plan.dir.join("extract.sbatch"), &extract)?;
    write(&plan.dir.join("task.sbatch"), &task)?;
    write(&plan.dir.join("merge.sbatch"), &merge)?;
    let tasks = plan.tasks();
    let mut s = format!(
        "#!/usr/bin/env bash\n# Curio on Slurm: `{}`, {} of {} runs pending, in {tasks} array tasks of up to {} runs.\n# Submit from a node with sbatch: bash {}\nset -euo pipefail\ndir={dir}\n",
        plan.name,
        plan.pending.len(),
        plan.runs.len(),
        r.runs_per_task,
        quote(&plan.dir.join("submit.sh")),
    );
    s.push_str("id() { local out; out=$(sbatch --parsable \"$@\"); echo \"${out%%;*}\"; }\n");
    if tasks > 0 {
        s.push_str(&format!(
            "extract=$(id --output=\"$dir/logs/extract.out\" \"$dir/extract.sbatch\")\n\
             array=$(id --dependency=\"afterok:$extract\" --kill-on-invalid-dep=yes --array=0-{} --output=\"$dir/logs/task-%a.out\" \"$dir/task.sbatch\")\n\
             merge=$(id --dependency=\"afterany:$array\" --output=\"$dir/logs/merge.out\" \"$dir/merge.sbatch\")\n\
             echo \"extract $extract\" > \"$dir/jobs.txt\"\necho \"array $array\" >> \"$dir/jobs.txt\"\n",
            tasks - 1
        ));
    } else {
        s.push_str(
            "merge=$(id --output=\"$dir/logs/merge.out\" \"$dir/merge.sbatch\")\n: > \"$dir/jobs.txt\"\n",
        );
    }
    s.push_str(&format!(
        "echo \"merge $merge\" >> \"$dir/jobs.txt\"\necho \"submitted {tasks} array tasks; results in $dir once job $merge ends (logs in $dir/logs)\"\n"
    ));
    let submit = plan.dir.join("submit.sh");
    write(&submit, &s)?;
    Ok(submit)
}
