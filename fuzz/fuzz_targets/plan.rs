//! A Slurm plan (`plan.json`): loaded and checked as a task loads it, then walked as the tasks
//! walk it (every task's runs, their cells, strategies and output folders).
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("plan.json"), data).unwrap();
    let registry = curio_registry::Registry::with_builtins();
    if let Ok(plan) = curio_slurm::Plan::load_for(dir.path(), &registry) {
        for t in 0..plan.tasks().min(10_000) {
            for &i in plan.task_runs(t) {
                let r = &plan.runs[i];
                let cfg = &plan.cells[r.cell].config;
                let _ = cfg.build_strategy(r.strategy, &registry);
                let _ = plan.cell_dir(r.cell);
            }
            let _ = plan.task_log(t);
        }
    }
});
