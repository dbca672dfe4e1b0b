//! Which build of llama.cpp's CPU compute code runs, chosen at start for the machine.
//!
//! The compute code is a module loaded with ggml's backend loader, built in variants beside the
//! binary (`build.rs`): `avx2`, ggml's x86-64 default (AVX, AVX2, FMA, F16C, BMI2), and `avx512`,
//! which adds AVX-512 F/BW/DQ/VL, VBMI, VNNI and BF16. [`load`] takes the first variant whose
//! every instruction set this CPU *and* its operating system allow — `is_x86_feature_detected!`
//! reads XCR0, so AVX-512 counts only where the OS saves its registers — and never relies on
//! ggml's own variant scoring, which reads CPUID alone. No variant uses AMX: a CPU can report it
//! where the VM faults on its first tile instruction. `INTELIPLAN_CPU=avx2` forces a variant (the
//! fallback a CPU without AVX-512 gets); `/robot`, `--version` and `bench llm` say which runs.

use std::ffi::{CStr, CString};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// One build of the CPU module: its name, file, and the instruction sets it executes
/// (`is_x86_feature_detected!` names).
#[derive(Debug)]
pub struct Variant {
    pub name: &'static str,
    file: &'static str,
    needs: &'static [&'static str],
}

const BASELINE: &[&str] = &["sse4.2", "avx", "avx2", "fma", "f16c", "bmi2"];

/// Best first.
pub const VARIANTS: &[Variant] = &[
    Variant {
        name: "avx512",
        file: "libggml-cpu-avx512.so",
        needs: &[
            "sse4.2",
            "avx",
            "avx2",
            "fma",
            "f16c",
            "bmi2",
            "avx512f",
            "avx512bw",
            "avx512dq",
            "avx512vl",
            "avx512vbmi",
            "avx512vnni",
            "avx512bf16",
        ],
    },
    Variant {
        name: "avx2",
        file: "libggml-cpu.so",
        needs: BASELINE,
    },
];

/// The environment variable that forces a variant by name.
pub const FORCE_VAR: &str = "INTELIPLAN_CPU";

/// Whether this CPU and its OS allow an instruction set (`None`: not an x86-64 machine, or a
/// name this table does not know).
fn allowed(feature: &str) -> Option<bool> {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        Some(match feature {
            "sse4.2" => has!("sse4.2"),
            "avx" => has!("avx"),
            "avx2" => has!("avx2"),
            "fma" => has!("fma"),
            "f16c" => has!("f16c"),
            "bmi2" => has!("bmi2"),
            "avx512f" => has!("avx512f"),
            "avx512bw" => has!("avx512bw"),
            "avx512dq" => has!("avx512dq"),
            "avx512vl" => has!("avx512vl"),
            "avx512vbmi" => has!("avx512vbmi"),
            "avx512vnni" => has!("avx512vnni"),
            "avx512bf16" => has!("avx512bf16"),
            "avxvnni" => has!("avxvnni"),
            _ => return None,
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = feature;
        None
    }
}

/// The variant to run: the one `forced` names (refused where the machine does not allow it),
/// else the best the machine allows.
pub fn choose(
    forced: Option<&str>,
    allows: impl Fn(&str) -> bool,
) -> Result<&'static Variant, String> {
    let missing = |v: &Variant| -> Vec<&'static str> {
        v.needs.iter().copied().filter(|f| !allows(f)).collect()
    };
    if let Some(name) = forced {
        let Some(v) = VARIANTS.iter().find(|v| v.name == name) else {
            let known: Vec<&str> = VARIANTS.iter().map(|v| v.name).collect();
            return Err(format!(
                "{FORCE_VAR}={name} names no CPU variant (known: {})",
                known.join(", ")
            ));
        };
        let lacks = missing(v);
        if !lacks.is_empty() {
            return Err(format!(
                "{FORCE_VAR}={name}: this CPU or its OS does not allow {}",
                lacks.join(", ")
            ));
        }
        return Ok(v);
    }
    VARIANTS
        .iter()
        .find(|v| missing(v).is_empty())
        .ok_or_else(|| {
            let base = VARIANTS.last().expect("there is a baseline variant");
            format!(
                "llama.cpp's CPU code needs at least {}; this CPU or its OS does not allow {}",
                base.needs.join(", "),
                missing(base).join(", ")
            )
        })
}

/// The variant that runs in this process.
#[derive(Debug)]
pub struct Loaded {
    pub variant: &'static Variant,
    pub path: PathBuf,
    /// What the module says it was built with (ggml's names: AVX2, AVX512, …).
    pub features: Vec<String>,
    /// Chosen by `INTELIPLAN_CPU`, not for the machine.
    pub forced: bool,
}

/// llama.cpp and ggml log heavily to stderr; their lines go through `tracing` (once per
/// process), from before the CPU module loads.
pub fn route_logs() {
    static LOGS: std::sync::Once = std::sync::Once::new();
    LOGS.call_once(|| llama_cpp_2::send_logs_to_tracing(llama_cpp_2::LogOptions::default()));
}

/// Loads the CPU module once per process, before llama.cpp's backend is initialised.
pub fn load() -> Result<&'static Loaded, String> {
    static LOADED: OnceLock<Result<Loaded, String>> = OnceLock::new();
    LOADED
        .get_or_init(|| {
            route_logs();
            let forced = std::env::var(FORCE_VAR).ok().filter(|s| !s.is_empty());
            let variant = choose(forced.as_deref(), |f| allowed(f) == Some(true))?;
            let path = find(variant.file)?;
            load_module(variant, path, forced.is_some())
        })
        .as_ref()
        .map_err(Clone::clone)
}

/// Where the modules lie: beside the running binary (a test binary's folder has them too), else
/// where the build put them.
fn find(file: &str) -> Result<PathBuf, String> {
    let mut dirs: Vec<PathBuf> = Vec::new();
    if let Some(dir) = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(Path::to_path_buf))
    {
        dirs.push(dir);
    }
    dirs.push(PathBuf::from(env!("INTELIPLAN_CPU_MODULES_DIR")));
    dirs.iter()
        .map(|d| d.join(file))
        .find(|p| p.is_file())
        .ok_or_else(|| {
            let looked: Vec<String> = dirs.iter().map(|d| d.display().to_string()).collect();
            format!(
                "llama.cpp's CPU module {file} is not beside the binary (looked in {}); \
                 rebuild with `cargo build --release`",
                looked.join(", ")
            )
        })
}

fn load_module(variant: &'static Variant, path: PathBuf, forced: bool) -> Result<Loaded, String> {
    use llama_cpp_sys_2 as sys;
    let c_path = CString::new(path.as_os_str().as_encoded_bytes())
        .map_err(|_| format!("{} has a NUL byte in its path", path.display()))?;
    // SAFETY: a NUL-terminated path; ggml returns null when the module cannot be loaded.
    let reg = unsafe { sys::ggml_backend_load(c_path.as_ptr()) };
    if reg.is_null() {
        return Err(format!(
            "ggml could not load llama.cpp's CPU module {} ({} variant)",
            path.display(),
            variant.name
        ));
    }
    Ok(Loaded {
        variant,
        features: module_features(reg),
        path,
        forced,
    })
}

/// The features a loaded CPU module reports through ggml's `ggml_backend_get_features`.
fn module_features(reg: llama_cpp_sys_2::ggml_backend_reg_t) -> Vec<String> {
    use llama_cpp_sys_2 as sys;
    #[repr(C)]
    struct Feature {
        name: *const std::os::raw::c_char,
        value: *const std::os::raw::c_char,
    }
    type GetFeatures = unsafe extern "C" fn(sys::ggml_backend_reg_t) -> *const Feature;
    let name = c"ggml_backend_get_features";
    // SAFETY: `reg` is a registered backend; the address, when there is one, is the function
    // ggml's backends export under that name, returning a list ended by a null name.
    unsafe {
        let f = sys::ggml_backend_reg_get_proc_address(reg, name.as_ptr());
        if f.is_null() {
            return Vec::new();
        }
        let get: GetFeatures = std::mem::transmute(f);
        let mut p = get(reg);
        let mut out = Vec::new();
        while !p.is_null() && !(*p).name.is_null() {
            let value = CStr::from_ptr((*p).value).to_string_lossy();
            if value == "1" {
                out.push(CStr::from_ptr((*p).name).to_string_lossy().into_owned());
            }
            p = p.add(1);
        }
        out
    }
}

/// One line: which variant runs, what it uses, and what the machine would allow besides.
pub fn report() -> String {
    let l = match load() {
        Err(e) => return format!("llama.cpp CPU code not loaded: {e}"),
        Ok(l) => l,
    };
    let head = format!(
        "llama.cpp CPU variant {} ({})",
        l.variant.name,
        l.features.join(" ")
    );
    if l.forced {
        return format!("{head}, forced by {FORCE_VAR}");
    }
    // The one that runs first, then the others.
    let names: Vec<&str> = std::iter::once(l.variant.name)
        .chain(
            VARIANTS
                .iter()
                .map(|v| v.name)
                .filter(|&n| n != l.variant.name),
        )
        .collect();
    format!(
        "{head}, the best this CPU and OS allow of {}",
        names.join(", ")
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn machine(features: &'static [&'static str]) -> impl Fn(&str) -> bool {
        move |f| features.contains(&f)
    }

    #[test]
    fn the_best_allowed_variant_is_chosen_and_a_missing_set_is_named() {
        let avx2 = machine(BASELINE);
        assert_eq!(choose(None, &avx2).unwrap().name, "avx2");
        let all = machine(VARIANTS[0].needs);
        assert_eq!(choose(None, &all).unwrap().name, "avx512");
        assert_eq!(choose(Some("avx2"), &all).unwrap().name, "avx2");
        // AVX-512 that the OS does not enable (XCR0) reads as not allowed: the fallback runs.
        let no_vnni = |f: &str| VARIANTS[0].needs.contains(&f) && f != "avx512vnni";
        assert_eq!(choose(None, no_vnni).unwrap().name, "avx2");
        let e = choose(Some("avx512"), machine(BASELINE)).unwrap_err();
        assert!(e.contains("does not allow avx512f"), "{e}");
        let e = choose(Some("sse9"), &all).unwrap_err();
        assert!(
            e.contains("names no CPU variant (known: avx512, avx2)"),
            "{e}"
        );
        let e = choose(None, machine(&["sse4.2", "avx"])).unwrap_err();
        assert!(e.contains("does not allow avx2, fma, f16c, bmi2"), "{e}");
    }

    #[test]
    fn the_variant_this_machine_runs_is_loaded_and_reports_what_it_uses() {
        let loaded = load().expect("a CPU variant loads on the machine the tests run on");
        assert!(
            loaded.features.iter().any(|f| f == "AVX2"),
            "{:?}",
            loaded.features
        );
        if loaded.variant.name == "avx512" {
            assert!(loaded.features.iter().any(|f| f == "AVX512"));
        }
        let r = report();
        assert!(r.contains(loaded.variant.name), "{r}");
    }
}
