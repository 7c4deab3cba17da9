use std::io::Write;
use std::process::ExitCode;

use clap::Parser;
use wirecal::cli::{self, Cli};
use wirecal::text::sanitize_for_terminal as clean;

fn main() -> ExitCode {
    let args = Cli::parse();
    match cli::run(&args) {
        Ok(out) => {
            // Names, pose ids and file contents may hold escape sequences: nothing reaches
            // the terminal raw. A closed pipe (e.g. `| head`) is not an error worth a panic.
            let _ = std::io::stdout().write_all(clean(&out.stdout).as_bytes());
            if let Some(note) = out.note {
                let _ = writeln!(std::io::stderr(), "wirecal: {}", clean(&note));
            }
            ExitCode::from(out.code)
        }
        Err(e) => {
            let _ = writeln!(std::io::stderr(), "wirecal: {}", clean(&e.message));
            ExitCode::from(e.code)
        }
    }
}
