//! The command man pages under man/ are generated from the clap definitions; this test fails
//! when a checked-in page is stale. Regenerate with:
//! `WIRECAL_UPDATE_MAN=1 cargo test --test it manpages::`.

use std::path::PathBuf;

use clap::CommandFactory;
use wirecal::cli::Cli;

fn render(cmd: &clap::Command) -> Vec<u8> {
    let mut out = Vec::new();
    clap_mangen::Man::new(cmd.clone())
        .render(&mut out)
        .expect("render man page");
    out
}

#[test]
fn command_man_pages_are_current() {
    let man = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("man");
    let mut root = Cli::command();
    root.build();
    let mut pages = vec![("wirecal.1".to_owned(), render(&root))];
    for sub in root.get_subcommands().filter(|s| s.get_name() != "help") {
        // After `build`, a subcommand's display name is `wirecal-<name>`, as in git's pages.
        pages.push((format!("wirecal-{}.1", sub.get_name()), render(sub)));
    }
    let update = std::env::var_os("WIRECAL_UPDATE_MAN").is_some();
    let mut stale = Vec::new();
    for (file, text) in pages {
        let path = man.join(&file);
        if std::fs::read(&path).ok().as_deref() != Some(text.as_slice()) {
            if update {
                std::fs::write(&path, &text).unwrap();
            } else {
                stale.push(file);
            }
        }
    }
    assert!(
        stale.is_empty(),
        "stale man pages {stale:?}: run WIRECAL_UPDATE_MAN=1 cargo test --test it manpages::"
    );
}
