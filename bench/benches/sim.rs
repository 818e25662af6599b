//! `cargo bench -p bench`: the simulator's figures (docs/benchmarks.md).

fn main() {
    let suite = match sim_workers::Suite::builtin() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    match bench::sim::run(&suite, 5, 1) {
        Ok(b) => println!("{}", serde_json::to_string_pretty(&b).unwrap_or_default()),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    }
}
