//! Instruction sets: the kernel kinds, which of them this CPU runs, and the one way code is
//! compiled once per kind ([`multiversion!`]).
//!
//! What it is for: the crate is built for the baseline target (x86-64 SSE2, so one binary runs on
//! any x86 robot computer); the hot loops are compiled again for AVX-512 and AVX2 and picked by the
//! kind chosen at load. What it must never do: let code compiled for a kind run on a CPU without
//! that kind's features ([`KernelKind::resolve`] refuses such a kind at load).

/// A set of micro-kernels, each compiled for one instruction set and chosen at load.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KernelKind {
    /// 12 x 32 tile, 24 zmm accumulators.
    Avx512,
    /// 6 x 16 tile, 12 ymm accumulators.
    Avx2,
    /// 8 x 8 tile, 16 q accumulators.
    Neon,
    /// 4 x 8 tile, whatever the compiler makes of it.
    Portable,
}

/// The environment variable that picks the kernel kind of a policy loaded without an explicit
/// choice (`avx512`, `avx2`, `neon`, `portable`, or `detect`): how a whole test suite or a
/// deployed binary runs on a kind other than the best this CPU has.
pub const KERNEL_ENV: &str = "FLOWACTOR_KERNEL";

/// A kernel kind this CPU cannot run, or a name that is no kernel kind.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KernelError {
    #[error("kernel kind `{0}` needs CPU features this machine lacks ({features}); it runs: {runs}", features = .0.features(), runs = KernelKind::runnable_names())]
    Unsupported(KernelKind),
    #[error("unknown kernel kind `{0}` (expected detect, avx512, avx2, neon or portable)")]
    Unknown(String),
    #[error("{env}: {0}", env = KERNEL_ENV)]
    Environment(Box<KernelError>),
    #[error(
        "int8 convolutions run on the avx512 and avx2 kernel kinds; `{0}` has no integer kernels (load it with f32 or f16 weights)"
    )]
    NoInt8(KernelKind),
}

impl std::fmt::Display for KernelKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for KernelKind {
    type Err = KernelError;
    fn from_str(s: &str) -> Result<Self, KernelError> {
        Self::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| KernelError::Unknown(s.to_owned()))
    }
}

impl KernelKind {
    /// Every kind, fastest first.
    pub const ALL: [Self; 4] = [Self::Avx512, Self::Avx2, Self::Neon, Self::Portable];

    /// The kind's name as `FromStr` reads it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Avx512 => "avx512",
            Self::Avx2 => "avx2",
            Self::Neon => "neon",
            Self::Portable => "portable",
        }
    }

    /// The CPU features this kind's code is compiled with, as `/proc/cpuinfo` names them.
    pub(crate) fn features(self) -> &'static str {
        match self {
            // rustc's `avx512f` implies avx2, fma and f16c: a CPU (or a VM) without one of them
            // would run instructions it does not have.
            Self::Avx512 => "x86_64 avx512f avx2 fma f16c",
            Self::Avx2 => "x86_64 avx2 fma f16c",
            Self::Neon => "aarch64 neon",
            Self::Portable => "none",
        }
    }

    /// Whether this CPU has every feature this kind's code is compiled with or implies.
    pub fn supported(self) -> bool {
        match self {
            #[cfg(target_arch = "x86_64")]
            Self::Avx512 => {
                std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                    && std::arch::is_x86_feature_detected!("f16c")
            }
            #[cfg(target_arch = "x86_64")]
            Self::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                    && std::arch::is_x86_feature_detected!("f16c")
            }
            #[cfg(target_arch = "aarch64")]
            Self::Neon => true,
            Self::Portable => true,
            #[allow(unreachable_patterns)]
            _ => false,
        }
    }

    /// Whether this kind has integer tiles for int8 convolutions
    /// ([`WeightPrecision::Int8`](super::panel::WeightPrecision::Int8)): the portable tile would be
    /// slower than the f32 product it replaces, so the other kinds refuse int8 at load.
    pub fn has_int8(self) -> bool {
        matches!(self, Self::Avx512 | Self::Avx2)
    }

    /// The kinds this CPU runs, fastest first.
    pub fn runnable() -> impl Iterator<Item = Self> {
        Self::ALL.into_iter().filter(|k| k.supported())
    }

    pub(crate) fn runnable_names() -> String {
        Self::runnable().map(Self::name).collect::<Vec<_>>().join(", ")
    }

    /// The best kernel this CPU runs.
    pub fn detect() -> Self {
        Self::runnable().next().unwrap_or(Self::Portable)
    }

    /// The kind to load with: `requested` when given, else [`KERNEL_ENV`] when set (and not
    /// `detect`), else [`Self::detect`]; an error when the CPU cannot run the kind named.
    pub fn resolve(requested: Option<Self>) -> Result<Self, KernelError> {
        let kind = match requested {
            Some(k) => k,
            None => match std::env::var(KERNEL_ENV) {
                Ok(v) if !v.is_empty() && v != "detect" => {
                    let k: Self = v.parse().map_err(|e| KernelError::Environment(Box::new(e)))?;
                    if !k.supported() {
                        return Err(KernelError::Environment(Box::new(KernelError::Unsupported(k))));
                    }
                    k
                }
                _ => Self::detect(),
            },
        };
        if kind.supported() { Ok(kind) } else { Err(KernelError::Unsupported(kind)) }
    }
}

/// Defines `$name(kind, args..)`, which runs a body compiled for `kind`'s instruction set: the
/// `avx512` body with `avx512f,fma` enabled, the `avx2` body with `avx2,fma,f16c`, and the `other`
/// body as the crate is built (SSE2 on x86-64, NEON on aarch64) for every other kind.
///
/// Why a copy per kind: the code around the micro-kernels (tile stores, epilogues, packing, the
/// transforms) is vector code of the wide instruction set only when compiled for it. A body must
/// be `#[inline(always)]` so it is compiled into each copy, and its hot loops must be loops or
/// methods, not closures: a closure is compiled with the features of the function it is written
/// in, not of the one it is inlined into. The bodies are `unsafe fn`s; the generated function
/// forwards its caller's contract to them.
macro_rules! multiversion {
    (
        $(#[$meta:meta])*
        $vis:vis unsafe fn $name:ident($($arg:ident: $ty:ty),* $(,)?) {
            avx512 => $avx512:expr,
            avx2 => $avx2:expr,
            other => $other:expr $(,)?
        }
    ) => {
        $(#[$meta])*
        #[allow(clippy::too_many_arguments)]
        $vis unsafe fn $name(kind: $crate::native::linalg::isa::KernelKind, $($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,fma")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn avx512($($arg: $ty),*) {
                // SAFETY: forwarded from the caller of the function this copy belongs to.
                unsafe { ($avx512)($($arg),*) }
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma,f16c")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn avx2($($arg: $ty),*) {
                // SAFETY: forwarded from the caller of the function this copy belongs to.
                unsafe { ($avx2)($($arg),*) }
            }
            // SAFETY: `kind` is one this CPU runs (`KernelKind::resolve` checked its features when
            // the plan was loaded); the rest is the caller's contract, forwarded.
            unsafe {
                match kind {
                    #[cfg(target_arch = "x86_64")]
                    $crate::native::linalg::isa::KernelKind::Avx512 => avx512($($arg),*),
                    #[cfg(target_arch = "x86_64")]
                    $crate::native::linalg::isa::KernelKind::Avx2 => avx2($($arg),*),
                    _ => ($other)($($arg),*),
                }
            }
        }
    };
}
pub(crate) use multiversion;

/// Stamps one test per kernel kind for each test body `fn $name(kind: KernelKind)` named: a module
/// `$name` beside it with the tests `avx512`, `avx2`, `neon` and `portable`, so a failure names
/// its kind and hides no other. A kind this CPU cannot run is not run: its test checks that the
/// kind is refused by name at load and says on stderr that the body did not run (see
/// [`run_or_report`]).
#[cfg(test)]
macro_rules! kernel_tests {
    ($($name:ident),+ $(,)?) => {$(
        mod $name {
            use $crate::native::linalg::isa::{KernelKind, run_or_report};

            #[test]
            fn avx512() {
                run_or_report(KernelKind::Avx512, super::$name)
            }

            #[test]
            fn avx2() {
                run_or_report(KernelKind::Avx2, super::$name)
            }

            #[test]
            fn neon() {
                run_or_report(KernelKind::Neon, super::$name)
            }

            #[test]
            fn portable() {
                run_or_report(KernelKind::Portable, super::$name)
            }
        }
    )+};
}
#[cfg(test)]
pub(crate) use kernel_tests;

/// Runs `test` on `kind` when this CPU runs it. Otherwise the kind's code must not run here: it
/// checks that loading with the kind is refused by name (as a policy would be) and reports on
/// stderr that the test's body did not run (`cargo test -- --nocapture` shows it).
#[cfg(test)]
pub(crate) fn run_or_report(kind: KernelKind, test: fn(KernelKind)) {
    if kind.supported() {
        test(kind);
        return;
    }
    match KernelKind::resolve(Some(kind)) {
        Err(KernelError::Unsupported(k)) => assert_eq!(k, kind),
        other => panic!("kernel kind {kind} is not supported here, yet resolving it gave {other:?}"),
    }
    eprintln!(
        "kernel kind {kind}: not run, this CPU lacks {} (it runs: {})",
        kind.features(),
        KernelKind::runnable_names()
    );
}
