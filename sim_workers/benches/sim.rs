//! `cargo bench -p sim_workers`: the simulator's figures (see the README).

fn main() {
    let suite = match sim_workers::Suite::builtin() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    match sim_workers::bench::run(&suite, 5, 1) {
        Ok(b) => println!("{}", serde_json::to_string_pretty(&b).unwrap_or_default()),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    }
}
