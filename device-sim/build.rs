//! Registers the built-in scenes by their files: every `scenes/NAME.toml`
//! becomes `("NAME", include_str!(…))` in `BUILTIN` (src/scene.rs), so a new
//! scene is a file (and, for a `fault-…` scene, its row in the fault
//! matrix). Writes `$OUT_DIR/builtin_scenes.rs`; nothing else.
//!
//! The order is by family, then by name: the helical-channel scenes, the
//! reference fluids (`water`, then `oil` and its variants), the muds, the
//! quick demo rigs, the fault matrix, the load scenes; a name of no family
//! comes last. It is what `device-sim scenes` lists and what a scene error
//! names as the built-ins ("…, water, oil, …").

use std::fmt::Write as _;
use std::path::Path;

/// The families, in their order: a name's family is the first prefix it
/// starts with.
const FAMILIES: &[&str] = &[
    "helical-",
    "concentric-",
    "water",
    "oil",
    "mud-",
    "quick-",
    "fault-",
    "load-",
];

fn main() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes");
    println!("cargo:rerun-if-changed={}", dir.display());
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|entry| {
            entry
                .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
                .path()
        })
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .map(|p| {
            let stem = p.file_stem().and_then(|s| s.to_str());
            let name = stem.unwrap_or_else(|| panic!("{}: not a UTF-8 name", p.display()));
            assert!(
                !name.is_empty()
                    && name
                        .bytes()
                        .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-'),
                "{}: a scene's name is lower-case letters, digits and '-'",
                p.display()
            );
            name.to_string()
        })
        .collect();
    let family = |n: &str| {
        FAMILIES
            .iter()
            .position(|f| n.starts_with(f))
            .unwrap_or(FAMILIES.len())
    };
    names.sort_by(|a, b| family(a).cmp(&family(b)).then_with(|| a.cmp(b)));
    let mut out = String::from("&[\n");
    for n in &names {
        let path = dir.join(format!("{n}.toml"));
        let _ = writeln!(
            out,
            "    ({n:?}, include_str!({:?})),",
            path.display().to_string()
        );
    }
    out.push_str("]\n");
    let dest =
        Path::new(&std::env::var("OUT_DIR").expect("cargo sets OUT_DIR")).join("builtin_scenes.rs");
    std::fs::write(&dest, out).unwrap_or_else(|e| panic!("{}: {e}", dest.display()));
}
