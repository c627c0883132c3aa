//! Compiles `schemas/*.proto` with protox (pure Rust, no protoc) and embeds the FileDescriptorSet,
//! imports included, so each MCAP channel can carry the schema of our own messages.
use std::{env, fs, path::PathBuf};

use prost::Message;

fn main() {
    record_git_revision();
    println!("cargo:rerun-if-changed=schemas/pushbox.proto");
    let mut descriptors =
        protox::compile(["schemas/pushbox.proto"], ["schemas"]).expect("compile schemas/pushbox.proto");
    prost_build::Config::new()
        .compile_fds(descriptors.clone())
        .expect("generate Rust code from schemas/pushbox.proto");
    // Source locations only bloat the schema record in every log; readers need the types.
    for file in &mut descriptors.file {
        file.source_code_info = None;
    }
    let out = PathBuf::from(env::var_os("OUT_DIR").expect("OUT_DIR is set by cargo"));
    fs::write(out.join("pushbox_descriptor.bin"), descriptors.encode_to_vec())
        .expect("write the descriptor set");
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
