use std::io::Write;
use std::process::ExitCode;

use clap::Parser;
use wirecal::cli::{self, Cli};

fn main() -> ExitCode {
    let args = Cli::parse();
    match cli::run(&args) {
        Ok(out) => {
            // A closed pipe (e.g. `| head`) is not an error worth a panic.
            let _ = std::io::stdout().write_all(out.stdout.as_bytes());
            if let Some(note) = out.note {
                let _ = writeln!(std::io::stderr(), "wirecal: {note}");
            }
            ExitCode::from(out.code)
        }
        Err(e) => {
            let _ = writeln!(std::io::stderr(), "wirecal: {}", e.message);
            ExitCode::from(e.code)
        }
    }
}
