//! Which instruction sets llama.cpp's CPU backend was built for, and which of the others this
//! CPU *and* its operating system allow (a feature the CPU reports but the OS has not enabled
//! faults on first use, as AMX does in some virtual machines): `/robot`, `--version` and
//! `bench llm` say both, so a slower build than the machine could run is never silent.

/// One instruction set: its name, whether this build of ggml uses it, whether this machine
/// allows it (`None`: not detectable here).
struct Feature {
    name: &'static str,
    built: bool,
    allowed: Option<bool>,
}

fn features() -> Vec<Feature> {
    use llama_cpp_sys_2 as sys;
    type Flag = unsafe extern "C" fn() -> std::os::raw::c_int;
    #[cfg(target_arch = "x86_64")]
    macro_rules! allowed {
        ($f:tt) => {
            Some(std::arch::is_x86_feature_detected!($f))
        };
    }
    #[cfg(not(target_arch = "x86_64"))]
    macro_rules! allowed {
        ($f:tt) => {
            None
        };
    }
    // (name, ggml's compile-time flag, whether this machine allows it)
    let table: &[(&'static str, Flag, Option<bool>)] = &[
        ("AVX", sys::ggml_cpu_has_avx, allowed!("avx")),
        ("AVX2", sys::ggml_cpu_has_avx2, allowed!("avx2")),
        ("FMA", sys::ggml_cpu_has_fma, allowed!("fma")),
        ("F16C", sys::ggml_cpu_has_f16c, allowed!("f16c")),
        ("AVX-512", sys::ggml_cpu_has_avx512, allowed!("avx512f")),
        (
            "AVX-512 VBMI",
            sys::ggml_cpu_has_avx512_vbmi,
            allowed!("avx512vbmi"),
        ),
        (
            "AVX-512 VNNI",
            sys::ggml_cpu_has_avx512_vnni,
            allowed!("avx512vnni"),
        ),
        (
            "AVX-512 BF16",
            sys::ggml_cpu_has_avx512_bf16,
            allowed!("avx512bf16"),
        ),
        ("AVX-VNNI", sys::ggml_cpu_has_avx_vnni, allowed!("avxvnni")),
        // Whether the OS lets a process use the tile registers is not detectable without asking
        // the kernel for them; the build never enables AMX unless told.
        ("AMX-INT8", sys::ggml_cpu_has_amx_int8, None),
    ];
    table
        .iter()
        .map(|&(name, flag, allowed)| Feature {
            name,
            // SAFETY: these ggml functions only return compile-time constants of the linked
            // build.
            built: unsafe { flag() } != 0,
            allowed,
        })
        .collect()
}

/// One line: what the CPU backend runs, and what the machine would allow besides.
pub fn report() -> String {
    let f = features();
    let built: Vec<&str> = f.iter().filter(|x| x.built).map(|x| x.name).collect();
    let unused: Vec<&str> = f
        .iter()
        .filter(|x| !x.built && x.allowed == Some(true))
        .map(|x| x.name)
        .collect();
    let missing: Vec<&str> = f
        .iter()
        .filter(|x| x.built && x.allowed == Some(false))
        .map(|x| x.name)
        .collect();
    let mut line = format!(
        "llama.cpp CPU backend built for {}{}",
        std::env::consts::ARCH,
        if built.is_empty() {
            String::new()
        } else {
            format!(" + {}", built.join(", "))
        }
    );
    if !unused.is_empty() {
        line.push_str(&format!(
            "; this CPU and OS also allow {} (unused by this build)",
            unused.join(", ")
        ));
    }
    if !missing.is_empty() {
        line.push_str(&format!(
            "; this machine does not allow {} (the build may fault)",
            missing.join(", ")
        ));
    }
    line
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_report_names_the_build_and_never_claims_an_unusable_feature() {
        let r = super::report();
        assert!(r.starts_with("llama.cpp CPU backend built for "), "{r}");
        // The test runs on the build it describes: whatever it was built for, this machine runs.
        assert!(!r.contains("does not allow"), "{r}");
    }
}
