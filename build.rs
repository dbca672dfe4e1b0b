//! Builds the CPU variants of llama.cpp's compute code that `src/adapters/llm/cpu.rs` chooses between
//! at start.
//!
//! llama-cpp-sys-2 builds llama.cpp as shared libraries with ggml's backend loader on
//! (`GGML_BACKEND_DL`, set in `.cargo/config.toml`), so the CPU backend is a module,
//! `libggml-cpu.so`, built for ggml's x86-64 default (AVX, AVX2, FMA, F16C, BMI2). This script
//! builds one more from the same llama.cpp source with AVX-512 (F, BW, DQ, VL, VBMI, VNNI, BF16;
//! never AMX) and puts both, with the shared libraries the binaries link, beside the binaries
//! (`target/<profile>` and its `deps`, where the test binaries are), which find them through an
//! `$ORIGIN` run path. One extra compile of ggml's CPU code (about two minutes on 2 cores)
//! rather than the 14 x86 ones of ggml's own all-variants build.

use std::path::{Path, PathBuf};

/// The extra variant's file name.
const AVX512_FILE: &str = "libggml-cpu-avx512.so";
/// Every instruction-set switch of ggml, as the AVX-512 variant sets it; the other switches are
/// copied from the baseline's build.
const AVX512_SWITCHES: &[(&str, bool)] = &[
    ("GGML_NATIVE", false),
    ("GGML_SSE42", true),
    ("GGML_AVX", true),
    ("GGML_AVX2", true),
    ("GGML_BMI2", true),
    ("GGML_FMA", true),
    ("GGML_F16C", true),
    ("GGML_AVX_VNNI", false),
    ("GGML_AVX512", true),
    ("GGML_AVX512_VBMI", true),
    ("GGML_AVX512_VNNI", true),
    ("GGML_AVX512_BF16", true),
    ("GGML_AMX_TILE", false),
    ("GGML_AMX_INT8", false),
    ("GGML_AMX_BF16", false),
];

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    let target_os = std::env::var("CARGO_CFG_TARGET_OS").unwrap_or_default();
    let target_arch = std::env::var("CARGO_CFG_TARGET_ARCH").unwrap_or_default();
    if target_os != "linux" {
        panic!(
            "inteliplan builds llama.cpp's CPU variants for Linux only (this target: {target_os})"
        );
    }
    // The binaries find llama.cpp's shared libraries and the CPU modules beside themselves.
    println!("cargo:rustc-link-arg=-Wl,-rpath,$ORIGIN");

    let out_dir = PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    // OUT_DIR is target/<profile>/build/<pkg>-<hash>/out.
    let profile_dir = out_dir
        .ancestors()
        .nth(3)
        .expect("OUT_DIR lies three folders under the profile's")
        .to_path_buf();
    let sys_out = sys_out_dir();
    let cache_path = sys_out.join("build/CMakeCache.txt");
    let cache = std::fs::read_to_string(&cache_path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", cache_path.display()));
    let source = llama_source(&cache, &cache_path);
    println!(
        "cargo:rerun-if-changed={}",
        source.join("ggml/src").display()
    );

    let mut modules = vec![(sys_out.join("bin/libggml-cpu.so"), "libggml-cpu.so")];
    if target_arch == "x86_64" {
        modules.push((build_avx512(&source, &cache, &out_dir), AVX512_FILE));
    }
    let libs = shared_libraries(&sys_out);
    for dir in [profile_dir.clone(), profile_dir.join("deps")] {
        std::fs::create_dir_all(&dir).expect("the profile folder can be made");
        for (from, name) in modules
            .iter()
            .map(|(p, n)| (p.clone(), n.to_string()))
            .chain(libs.iter().map(|p| {
                let n = p.file_name().unwrap().to_string_lossy().into_owned();
                (p.clone(), n)
            }))
        {
            place(&from, &dir.join(name));
        }
    }
    println!(
        "cargo:rustc-env=INTELIPLAN_CPU_MODULES_DIR={}",
        profile_dir.display()
    );
}

/// llama-cpp-sys-2's OUT_DIR, from the ggml CMake package folder it announces
/// (`DEP_LLAMA_GGML_CMAKE_DIR` = `<out>/lib/cmake`).
fn sys_out_dir() -> PathBuf {
    let cmake_dir = std::env::var("DEP_LLAMA_GGML_CMAKE_DIR").expect(
        "llama-cpp-sys-2 announces its ggml CMake folder (DEP_LLAMA_GGML_CMAKE_DIR); \
         a llama-cpp-sys-2 without it is not supported",
    );
    PathBuf::from(cmake_dir)
        .ancestors()
        .nth(2)
        .expect("the ggml CMake folder lies two under the build's output")
        .to_path_buf()
}

/// The llama.cpp source llama-cpp-sys-2 built, read from its CMake cache, so the variant is
/// compiled from exactly that source.
fn llama_source(cache: &str, cache_path: &Path) -> PathBuf {
    let dir = cache
        .lines()
        .find_map(|l| l.strip_prefix("CMAKE_HOME_DIRECTORY:INTERNAL="))
        .unwrap_or_else(|| panic!("{} names no source folder", cache_path.display()));
    PathBuf::from(dir)
}

/// ggml's CPU module with AVX-512, configured as llama-cpp-sys-2 configures llama.cpp (its
/// crate leaves out what ggml's own project needs to stand alone) but for the instruction
/// sets, and built alone (the `ggml-cpu` target and ggml-base under it).
fn build_avx512(source: &Path, sys_cache: &str, out_dir: &Path) -> PathBuf {
    let mut config = cmake::Config::new(source);
    config
        .out_dir(out_dir.join("avx512"))
        .profile("Release")
        .define("BUILD_SHARED_LIBS", "ON")
        .build_target("ggml-cpu");
    // Every other ggml switch as the baseline has it (OpenMP, repacking, llamafile, the loader),
    // so the two modules differ in their instruction sets alone.
    for (key, value) in ggml_switches(sys_cache) {
        config.define(key, value);
    }
    for off in [
        "LLAMA_BUILD_TESTS",
        "LLAMA_BUILD_EXAMPLES",
        "LLAMA_BUILD_SERVER",
        "LLAMA_BUILD_TOOLS",
        "LLAMA_BUILD_APP",
        "LLAMA_BUILD_COMMON",
        "LLAMA_CURL",
    ] {
        config.define(off, "OFF");
    }
    for (switch, on) in AVX512_SWITCHES {
        config.define(switch, if *on { "ON" } else { "OFF" });
    }
    let dst = config.build();
    let built = dst.join("build/bin/libggml-cpu.so");
    if !built.is_file() {
        panic!(
            "ggml's AVX-512 CPU module was not built at {}",
            built.display()
        );
    }
    built
}

/// The `GGML_*` switches (booleans) of llama-cpp-sys-2's CMake cache but the instruction-set
/// ones, which the variant sets itself.
fn ggml_switches(cache: &str) -> Vec<(String, String)> {
    let isa = |key: &str| AVX512_SWITCHES.iter().any(|(s, _)| *s == key);
    cache
        .lines()
        .filter_map(|l| {
            let (key, value) = l.split_once(":BOOL=")?;
            (key.starts_with("GGML_") && !isa(key)).then(|| (key.to_string(), value.to_string()))
        })
        .collect()
}

/// The shared libraries llama-cpp-sys-2 installed (`libllama.so`, `libggml.so`,
/// `libggml-base.so` and their versioned names), symbolic links resolved.
fn shared_libraries(sys_out: &Path) -> Vec<PathBuf> {
    let mut libs = Vec::new();
    for dir in ["lib", "lib64"] {
        let Ok(entries) = std::fs::read_dir(sys_out.join(dir)) else {
            continue;
        };
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.starts_with("lib") && name.contains(".so") {
                libs.push(entry.path());
            }
        }
    }
    libs.sort();
    libs
}

/// Copies `from` (following links) to `to` unless `to` already has the same bytes; a copy, not
/// a link, so a rebuilt library never leaves a stale one behind.
fn place(from: &Path, to: &Path) {
    let new = std::fs::read(from).unwrap_or_else(|e| panic!("cannot read {}: {e}", from.display()));
    if std::fs::read(to).is_ok_and(|old| old == new) {
        return;
    }
    // Replace rather than write through: `to` may be a hard link to the source.
    let _ = std::fs::remove_file(to);
    std::fs::write(to, &new).unwrap_or_else(|e| panic!("cannot write {}: {e}", to.display()));
}
