//! The server crate's top-level modules depend on one another one way: no module reaches, through
//! `crate::…` paths, a module that reaches back to it. The layering is the README's module map;
//! this test reads the sources (test modules left out) and fails on the first cycle, naming it.

#![allow(clippy::unwrap_used)] // Test helpers outside #[test] functions panic on purpose.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

fn sources(path: &Path, out: &mut Vec<String>) {
    if path.is_dir() {
        for e in std::fs::read_dir(path).unwrap() {
            sources(&e.unwrap().path(), out);
        }
    } else if path.extension().is_some_and(|x| x == "rs") {
        let text = std::fs::read_to_string(path).unwrap();
        // Unit tests may use anything; only the shipped code counts.
        out.push(text.split("#[cfg(test)]\nmod tests").next().unwrap_or_default().to_owned());
    }
}

fn graph() -> BTreeMap<String, BTreeSet<String>> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut graph = BTreeMap::new();
    for e in std::fs::read_dir(&src).unwrap() {
        let path = e.unwrap().path();
        let name = path.file_stem().unwrap().to_string_lossy().into_owned();
        if name == "lib" || name == "main" {
            continue;
        }
        let mut texts = Vec::new();
        sources(&path, &mut texts);
        let mut deps = BTreeSet::new();
        for t in &texts {
            for (i, _) in t.match_indices("crate::") {
                let rest = &t[i + "crate::".len()..];
                let m: String = rest.chars().take_while(|c| c.is_ascii_lowercase() || *c == '_').collect();
                if !m.is_empty() && m != name {
                    deps.insert(m);
                }
            }
        }
        graph.insert(name, deps);
    }
    graph
}

/// A path from `from` back to `to`, if there is one.
fn path_to(
    graph: &BTreeMap<String, BTreeSet<String>>,
    from: &str,
    to: &str,
    seen: &mut BTreeSet<String>,
) -> Option<Vec<String>> {
    for d in graph.get(from).into_iter().flatten() {
        if d == to {
            return Some(vec![d.clone()]);
        }
        if seen.insert(d.clone())
            && let Some(mut p) = path_to(graph, d, to, seen)
        {
            p.insert(0, d.clone());
            return Some(p);
        }
    }
    None
}

#[test]
fn no_top_level_module_imports_in_a_cycle() {
    let g = graph();
    assert!(g.len() >= 10 && g.contains_key("control") && g.contains_key("record"), "modules found: {g:?}");
    assert!(g["record"].contains("protocol"), "the scan sees imports: {:?}", g["record"]);
    for (m, deps) in &g {
        for d in deps {
            if let Some(back) = path_to(&g, d, m, &mut BTreeSet::new()) {
                panic!("{m} → {d} → {} is a cycle", back.join(" → "));
            }
        }
    }
    // The layer at the bottom depends on nothing of the crate's.
    assert!(g["sync"].is_empty(), "sync depends on {:?}", g["sync"]);
    // The robot's wire formats and the task's stages are their own crates, re-exported as `robot`
    // and `stage`: no module of either name may grow back here, where it could reach into the
    // server.
    assert!(!g.contains_key("robot"), "server/src/robot is back; the wire formats live in robot/ (stageact-robot)");
    assert!(!g.contains_key("stage"), "server/src/stage is back; the stages live in task/ (stageact-task)");
}

/// One crate's normal `[dependencies]` (not the dev ones), by name.
fn dependencies(krate: &str) -> Vec<String> {
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(krate).join("Cargo.toml");
    let text = std::fs::read_to_string(&manifest).unwrap();
    let table: toml::Table = text.parse().unwrap_or_else(|e| panic!("{}: {e}", manifest.display()));
    let deps = table
        .get("dependencies")
        .and_then(toml::Value::as_table)
        .unwrap_or_else(|| panic!("{}: no [dependencies] table", manifest.display()));
    let names: Vec<String> = deps.keys().cloned().collect();
    assert!(names.iter().any(|n| n == "serde"), "{}: the scan reads the table: {names:?}", manifest.display());
    names
}

/// The wire-format crate and the task's crate build without async, network, graphics or physics
/// code, and the simulator without async or network code or the console: their normal
/// dependencies name none of those crates, nor the server.
#[test]
fn the_robot_task_and_simulator_crates_have_no_async_or_network_dependency() {
    let console = ["tokio", "zenoh", "axum", "zeromq", "futures-util", "stageact-server", "stageact-policy"];
    for krate in ["robot", "task", "sim"] {
        let names = dependencies(krate);
        let banned: Vec<&str> = match krate {
            "sim" => console.to_vec(),
            _ => console.iter().copied().chain(["wgpu", "rapier3d", "stageact-sim"]).collect(),
        };
        for b in banned {
            assert!(!names.iter().any(|n| n == b), "{krate}/Cargo.toml: [dependencies] names {b}");
        }
    }
    // The other way round: the simulator's physics and rendering live in stageact-sim only, so
    // simulator code written into the server would not compile.
    let server = dependencies("server");
    assert!(server.iter().any(|n| n == "stageact-sim"), "the scan reads the server's table: {server:?}");
    for b in ["rapier3d", "wgpu", "pollster", "bytemuck", "stageact-jpeg"] {
        assert!(
            !server.iter().any(|n| n == b),
            "server/Cargo.toml: [dependencies] names {b}, which is the simulator's"
        );
    }
}
