//! Compiles `schemas/*.proto` with protox (pure Rust, no protoc) and embeds each file's
//! FileDescriptorSet, imports included, so each MCAP channel can carry the schema of our own
//! messages.
use std::{env, fs, path::PathBuf};

use prost::Message;

fn main() {
    record_git_revision();
    println!("cargo:rerun-if-changed=schemas/pushbox.proto");
    println!("cargo:rerun-if-changed=schemas/probe.proto");
    // One Rust module for both files (one package), generated from their joint descriptor set.
    let all = protox::compile(["schemas/pushbox.proto", "schemas/probe.proto"], ["schemas"])
        .expect("compile schemas/pushbox.proto and schemas/probe.proto");
    prost_build::Config::new()
        .compile_fds(all)
        .expect("generate Rust code from schemas/*.proto");
    // The schema data of the channels: each file's own set with its imports. `pushbox.proto`'s set
    // is exactly what logs without probes always carried.
    let out = PathBuf::from(env::var_os("OUT_DIR").expect("OUT_DIR is set by cargo"));
    for (proto, name) in [("schemas/pushbox.proto", "pushbox_descriptor.bin"), ("schemas/probe.proto", "probe_descriptor.bin")] {
        let mut descriptors = protox::compile([proto], ["schemas"]).unwrap_or_else(|e| panic!("compile {proto}: {e}"));
        // Source locations only bloat the schema record in every log; readers need the types.
        for file in &mut descriptors.file {
            file.source_code_info = None;
        }
        fs::write(out.join(name), descriptors.encode_to_vec()).expect("write the descriptor set");
    }
}

/// Records the git revision for provenance when the source is a git checkout.
fn record_git_revision() {
    println!("cargo:rerun-if-changed=.git/HEAD");
    println!("cargo:rerun-if-changed=.git/refs/heads");
    let revision = std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string());
    if let Some(revision) = revision {
        println!("cargo:rustc-env=PUSHBOX_GIT_REVISION={revision}");
    }
}
