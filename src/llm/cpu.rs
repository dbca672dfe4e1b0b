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
    // SAFETY: these ggml functions only return compile-time constants of the linked build.
    let built = |f: unsafe extern "C" fn() -> std::os::raw::c_int| unsafe { f() } != 0;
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
    vec![
        Feature {
            name: "AVX",
            built: built(sys::ggml_cpu_has_avx),
            allowed: allowed!("avx"),
        },
        Feature {
            name: "AVX2",
            built: built(sys::ggml_cpu_has_avx2),
            allowed: allowed!("avx2"),
        },
        Feature {
            name: "FMA",
            built: built(sys::ggml_cpu_has_fma),
            allowed: allowed!("fma"),
        },
        Feature {
            name: "F16C",
            built: built(sys::ggml_cpu_has_f16c),
            allowed: allowed!("f16c"),
        },
        Feature {
            name: "AVX-512",
            built: built(sys::ggml_cpu_has_avx512),
            allowed: allowed!("avx512f"),
        },
        Feature {
            name: "AVX-512 VBMI",
            built: built(sys::ggml_cpu_has_avx512_vbmi),
            allowed: allowed!("avx512vbmi"),
        },
        Feature {
            name: "AVX-512 VNNI",
            built: built(sys::ggml_cpu_has_avx512_vnni),
            allowed: allowed!("avx512vnni"),
        },
        Feature {
            name: "AVX-512 BF16",
            built: built(sys::ggml_cpu_has_avx512_bf16),
            allowed: allowed!("avx512bf16"),
        },
        Feature {
            name: "AVX-VNNI",
            built: built(sys::ggml_cpu_has_avx_vnni),
            allowed: allowed!("avxvnni"),
        },
        Feature {
            name: "AMX-INT8",
            built: built(sys::ggml_cpu_has_amx_int8),
            // Whether the OS lets a process use the tile registers is not detectable without
            // asking the kernel for them; the build never enables AMX unless told.
            allowed: None,
        },
    ]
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
