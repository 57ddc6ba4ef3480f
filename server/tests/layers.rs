//! The layering the crate documents (src/lib.rs): each module uses only the layers above
//! it, so that the env knows no nets, the block traits no candle model, and the service
//! never the trainer. Checked on the source text (comments left out).

use std::path::Path;

/// Each layer and the layers it may use.
const ALLOWED: &[(&str, &[&str])] = &[
    ("env", &[]),
    ("plan", &["env"]),
    ("ckpt.rs", &[]),
    ("nets", &["env", "plan", "ckpt"]),
    ("sim", &["env", "plan", "ckpt", "nets"]),
    ("serve", &["env", "plan", "nets", "sim"]),
    ("learn", &["env", "plan", "ckpt", "nets", "sim"]),
];

const LAYERS: &[&str] = &["env", "plan", "ckpt", "nets", "sim", "serve", "learn"];

fn sources(path: &Path, out: &mut Vec<std::path::PathBuf>) {
    if path.is_dir() {
        for e in std::fs::read_dir(path).unwrap() {
            sources(&e.unwrap().path(), out);
        }
    } else if path.extension().is_some_and(|e| e == "rs") {
        out.push(path.to_path_buf());
    }
}

#[test]
fn each_layer_uses_only_the_layers_above_it() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut broken = Vec::new();
    for (layer, allowed) in ALLOWED {
        let mut files = Vec::new();
        sources(&src.join(layer), &mut files);
        assert!(!files.is_empty(), "no sources for layer {layer}");
        for f in files {
            let text = std::fs::read_to_string(&f).unwrap();
            for (n, line) in text.lines().enumerate() {
                let code = line.split("//").next().unwrap_or("");
                for other in LAYERS {
                    let uses = code.contains(&format!("crate::{other}"))
                        || code.contains(&format!("gats_server::{other}"));
                    let own = layer.trim_end_matches(".rs") == *other;
                    if uses && !own && !allowed.contains(other) {
                        broken.push(format!("{}:{}: {layer} uses {other}", f.display(), n + 1));
                    }
                }
            }
        }
    }
    assert!(broken.is_empty(), "layering broken:\n{}", broken.join("\n"));
}
