/*
 * An LD_PRELOAD library that makes an AVX-512 x86-64 Linux machine look like an AVX2-only one to
 * every process started under it: CPUID faults (Linux's ARCH_SET_CPUID), and the handler answers
 * with the real values less the AVX-512, AVX-VNNI and AMX bits. Kernels that pick their
 * instructions by CPUID (onnxruntime's MLAS, oneDNN, Rust's is_x86_feature_detected) then take
 * their AVX2 paths. It is for benchmarks: comparing our AVX2 kernels with another library's on
 * the same machine, in one run, when no AVX2-only machine is at hand.
 *
 * It must never change anything but CPUID's answer. If the kernel or the CPU cannot fault on
 * CPUID, it says so on stderr and the process runs unmasked; scripts/avx2-only/run checks that.
 * A program that replaces the SIGSEGV handler (perf does; Rust's runtime and CPython do not)
 * dies at its next CPUID: run such a tool outside, `perf record -- scripts/avx2-only/run CMD`.
 */
#define _GNU_SOURCE
#include <cpuid.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/syscall.h>
#include <ucontext.h>
#include <unistd.h>

#define ARCH_SET_CPUID 0x1012

/* Leaf 7 sub-leaf 0. ebx: avx512 f, dq, ifma, pf, er, cd, bw, vl. */
#define MASK7_EBX ((1u << 16) | (1u << 17) | (1u << 21) | (1u << 26) | (1u << 27) | (1u << 28) | (1u << 30) | (1u << 31))
/* ecx: avx512 vbmi, vbmi2, vnni, bitalg, vpopcntdq. */
#define MASK7_ECX ((1u << 1) | (1u << 6) | (1u << 11) | (1u << 12) | (1u << 14))
/* edx: avx512 4vnniw, 4fmaps, vp2intersect, amx-bf16, avx512-fp16, amx-tile, amx-int8. */
#define MASK7_EDX ((1u << 2) | (1u << 3) | (1u << 8) | (1u << 22) | (1u << 23) | (1u << 24) | (1u << 25))
/* Leaf 7 sub-leaf 1, eax: avx-vnni, avx512-bf16, amx-fp16, avx-ifma. */
#define MASK71_EAX ((1u << 4) | (1u << 5) | (1u << 21) | (1u << 23))

static void on_segv(int sig, siginfo_t *info, void *context) {
    (void)info;
    ucontext_t *uc = context;
    greg_t *g = uc->uc_mcontext.gregs;
    const unsigned char *ip = (const unsigned char *)g[REG_RIP];
    if (ip[0] != 0x0f || ip[1] != 0xa2) {
        /* Not a CPUID: a real fault. Fall back to the default action, which the retried
         * instruction then takes. */
        signal(sig, SIG_DFL);
        return;
    }
    unsigned leaf = (unsigned)g[REG_RAX], sub = (unsigned)g[REG_RCX], a, b, c, d;
    syscall(SYS_arch_prctl, ARCH_SET_CPUID, 1);
    __cpuid_count(leaf, sub, a, b, c, d);
    syscall(SYS_arch_prctl, ARCH_SET_CPUID, 0);
    if (leaf == 7 && sub == 0) {
        b &= ~MASK7_EBX;
        c &= ~MASK7_ECX;
        d &= ~MASK7_EDX;
    } else if (leaf == 7 && sub == 1) {
        a &= ~MASK71_EAX;
    }
    g[REG_RAX] = a;
    g[REG_RBX] = b;
    g[REG_RCX] = c;
    g[REG_RDX] = d;
    g[REG_RIP] += 2;
}

__attribute__((constructor)) static void avx2_only(void) {
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_sigaction = on_segv;
    sa.sa_flags = SA_SIGINFO | SA_NODEFER;
    sigemptyset(&sa.sa_mask);
    if (sigaction(SIGSEGV, &sa, NULL) != 0 || syscall(SYS_arch_prctl, ARCH_SET_CPUID, 0) != 0) {
        fprintf(stderr, "avx2-only: this machine cannot fault on CPUID; running unmasked\n");
    }
}
