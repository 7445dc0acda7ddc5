//! The house reads bottom-up: each room (a top-level module of `src/`)
//! imports only the rooms above it in ARCHITECTURE.md's table.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The rooms of ARCHITECTURE.md's table, in order.
fn rooms_in_order() -> Vec<String> {
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("ARCHITECTURE.md"))
            .expect("ARCHITECTURE.md at the repository's root");
    let table = text
        .split("<!-- rooms:")
        .nth(1)
        .expect("ARCHITECTURE.md marks its rooms table with `<!-- rooms:`");
    table
        .lines()
        .skip_while(|l| !l.starts_with("| room"))
        .skip(2)
        .take_while(|l| l.starts_with("| `"))
        .map(|l| l[3..].split('`').next().unwrap().to_owned())
        .collect()
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The room of a file under `src/`, `None` for the crate's root files.
fn room_of(src: &Path, file: &Path) -> Option<String> {
    let rel = file.strip_prefix(src).unwrap();
    let first = rel.components().next()?.as_os_str().to_string_lossy();
    let name = first.trim_end_matches(".rs").to_owned();
    (name != "lib" && name != "main").then_some(name)
}

/// The rooms `text` names as `crate::ROOM`, outside comments and tests.
fn imported_rooms(text: &str) -> Vec<String> {
    let code = text.split("#[cfg(test)]").next().unwrap();
    let mut out = Vec::new();
    for line in code.lines() {
        let line = line.split("//").next().unwrap();
        let mut rest = line;
        while let Some(k) = rest.find("crate::") {
            rest = &rest[k + "crate::".len()..];
            let name: String = rest
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            out.push(name);
        }
    }
    out
}

#[test]
fn rooms_import_only_the_rooms_above_them() {
    let order = rooms_in_order();
    assert!(order.len() > 10, "the rooms table has {} rows", order.len());
    let position: BTreeMap<&str, usize> = order
        .iter()
        .enumerate()
        .map(|(k, r)| (r.as_str(), k))
        .collect();
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut found = std::collections::BTreeSet::new();
    let mut wrong = Vec::new();
    for file in &files {
        let Some(room) = room_of(&src, file) else {
            continue;
        };
        found.insert(room.clone());
        let Some(&mine) = position.get(room.as_str()) else {
            wrong.push(format!(
                "{}: room `{room}` is not in ARCHITECTURE.md",
                file.display()
            ));
            continue;
        };
        let text = std::fs::read_to_string(file).unwrap();
        for other in imported_rooms(&text) {
            if other == room {
                continue;
            }
            match position.get(other.as_str()) {
                Some(&theirs) if theirs < mine => {}
                Some(_) => wrong.push(format!(
                    "{} (room `{room}`) imports `{other}`, which is below it",
                    file.display()
                )),
                None => wrong.push(format!(
                    "{} imports `crate::{other}`, which ARCHITECTURE.md does not list",
                    file.display()
                )),
            }
        }
    }
    for room in &order {
        if !found.contains(room) {
            wrong.push(format!(
                "ARCHITECTURE.md lists `{room}`, which src/ does not have"
            ));
        }
    }
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
}

#[test]
fn the_room_check_sees_an_upward_import() {
    // The scanner itself: an import in code counts, one in a comment or a
    // test does not.
    let text = "use crate::session::run;\n// crate::daemon in a comment\nfn f() { crate::io::x(); }\n#[cfg(test)]\nmod tests { use crate::commands; }\n";
    assert_eq!(imported_rooms(text), ["session", "io"]);
}
