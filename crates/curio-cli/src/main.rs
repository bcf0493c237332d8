//! `curio`: the command line with every kind Curio ships.

fn main() -> std::process::ExitCode {
    curio_cli::main_with(|_| {})
}
