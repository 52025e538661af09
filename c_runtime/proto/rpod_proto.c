/*
 * rpod_proto.c: PROTOTYPE of output-blocked dense kernels for Cortex-M (scratch code for issue 10, not
 * flight code, not used by codegen). Measured by benchmarks/kernel_proto.py under QEMU.
 *
 * The step function below is the shipped policy's generated step (build/apollo/c/rpod_policy.c) with its
 * dense layers replaced: instead of one input row at a time over all outputs ("axpy": every output
 * accumulator is loaded and stored once per 4 inputs), each pass keeps PROTO_BLOCK output accumulators in
 * FPU registers for the whole input vector, and the weights are packed [block][input][PROTO_BLOCK]
 * (rpod_proto_weights.h, written by benchmarks/kernel_proto.py from the generated tables) so that they
 * stream through memory exactly once, in address order.
 *
 * Bit identity: every output is still b + x0 w0 + x1 w1 + ... summed in input order, one rounding per
 * multiply and per add (no FMA: -ffp-contract=off), which is exactly the order of today's kernels; the
 * results are identical bit for bit to rpod_policy_step (checked by the benchmark on the host and on the
 * targets). Included into this file: the generated rpod_policy.c (its constants and its step, renamed
 * rpod_policy.inc so it is not compiled twice).
 */
#include "rpod_proto.h"
#include "rpod_policy.inc"
#include "rpod_proto_weights.h"

#ifndef PROTO_BLOCK
#define PROTO_BLOCK 8
#endif
/* PROTO_ASM (block 8, Arm FPU builds only; the host always uses the C): 0 = C, 1 = vldm + vmul + vadd,
 * 2 = vldm + vmla (chained multiply-accumulate); 3 = C over lanes (vectorisable on the host) */
#ifndef PROTO_ASM
#define PROTO_ASM 0
#endif

#if PROTO_BLOCK == 4
/* y[4 nb] = b + x W for W packed [nb][n_in][4] */
static inline void proto_dense_f(size_t n_in, size_t nb, const float *restrict x, const float *restrict wp,
                                 const float *restrict b, float *restrict y)
{
    size_t j;
    size_t i;
    for (j = 0u; j < nb; ++j) {
        float a0 = b[0];
        float a1 = b[1];
        float a2 = b[2];
        float a3 = b[3];
        for (i = 0u; i < n_in; ++i) {
            const float xi = x[i];
            a0 = a0 + wp[0] * xi;
            a1 = a1 + wp[1] * xi;
            a2 = a2 + wp[2] * xi;
            a3 = a3 + wp[3] * xi;
            wp += 4;
        }
        y[0] = a0;
        y[1] = a1;
        y[2] = a2;
        y[3] = a3;
        b += 4;
        y += 4;
    }
}
#elif PROTO_ASM == 3
/* y[8 nb] = b + x W for W packed [nb][n_in][8], written over lanes: gcc vectorises the lane loops on x86
 * (SSE) and unrolls them into 8 register accumulators on Cortex-M; same order per output */
static inline void proto_dense_f(size_t n_in, size_t nb, const float *restrict x, const float *restrict wp,
                                 const float *restrict b, float *restrict y)
{
    size_t j;
    size_t i;
    size_t k;
    for (j = 0u; j < nb; ++j) {
        float a[8];
#pragma GCC unroll 8
        for (k = 0u; k < 8u; ++k) {
            a[k] = b[k];
        }
        for (i = 0u; i < n_in; ++i) {
            const float xi = x[i];
#pragma GCC unroll 8
            for (k = 0u; k < 8u; ++k) {
                a[k] = a[k] + wp[k] * xi;
            }
            wp += 8;
        }
#pragma GCC unroll 8
        for (k = 0u; k < 8u; ++k) {
            y[k] = a[k];
        }
        b += 8;
        y += 8;
    }
}
#else
/* y[8 nb] = b + x W for W packed [nb][n_in][8] */
static inline void proto_dense_f(size_t n_in, size_t nb, const float *restrict x, const float *restrict wp,
                                 const float *restrict b, float *restrict y)
{
    size_t j;
    size_t i;
    for (j = 0u; j < nb; ++j) {
        float a0 = b[0];
        float a1 = b[1];
        float a2 = b[2];
        float a3 = b[3];
        float a4 = b[4];
        float a5 = b[5];
        float a6 = b[6];
        float a7 = b[7];
        for (i = 0u; i < n_in; ++i) {
            const float xi = x[i];
#if PROTO_ASM == 1 && defined(__ARM_FP)
            /* one vldm for the 8 weights of this input, then the same 8 vmul + 8 vadd the C computes */
            __asm volatile("vldmia %[w]!, {s16-s23}\n\t"
                           "vmul.f32 s16, s16, %[x]\n\tvmul.f32 s17, s17, %[x]\n\t"
                           "vmul.f32 s18, s18, %[x]\n\tvmul.f32 s19, s19, %[x]\n\t"
                           "vmul.f32 s20, s20, %[x]\n\tvmul.f32 s21, s21, %[x]\n\t"
                           "vmul.f32 s22, s22, %[x]\n\tvmul.f32 s23, s23, %[x]\n\t"
                           "vadd.f32 %[a0], %[a0], s16\n\tvadd.f32 %[a1], %[a1], s17\n\t"
                           "vadd.f32 %[a2], %[a2], s18\n\tvadd.f32 %[a3], %[a3], s19\n\t"
                           "vadd.f32 %[a4], %[a4], s20\n\tvadd.f32 %[a5], %[a5], s21\n\t"
                           "vadd.f32 %[a6], %[a6], s22\n\tvadd.f32 %[a7], %[a7], s23"
                           : [w] "+r"(wp), [a0] "+t"(a0), [a1] "+t"(a1), [a2] "+t"(a2), [a3] "+t"(a3),
                             [a4] "+t"(a4), [a5] "+t"(a5), [a6] "+t"(a6), [a7] "+t"(a7)
                           : [x] "t"(xi)
                           : "s16", "s17", "s18", "s19", "s20", "s21", "s22", "s23", "memory");
#elif PROTO_ASM == 2 && defined(__ARM_FP)
            /* vmla.f32 is the chained (not fused) multiply-accumulate: the product is rounded, then added,
             * so each result equals vmul + vadd bit for bit (vfma would not) */
            __asm volatile("vldmia %[w]!, {s16-s23}\n\t"
                           "vmla.f32 %[a0], s16, %[x]\n\tvmla.f32 %[a1], s17, %[x]\n\t"
                           "vmla.f32 %[a2], s18, %[x]\n\tvmla.f32 %[a3], s19, %[x]\n\t"
                           "vmla.f32 %[a4], s20, %[x]\n\tvmla.f32 %[a5], s21, %[x]\n\t"
                           "vmla.f32 %[a6], s22, %[x]\n\tvmla.f32 %[a7], s23, %[x]"
                           : [w] "+r"(wp), [a0] "+t"(a0), [a1] "+t"(a1), [a2] "+t"(a2), [a3] "+t"(a3),
                             [a4] "+t"(a4), [a5] "+t"(a5), [a6] "+t"(a6), [a7] "+t"(a7)
                           : [x] "t"(xi)
                           : "s16", "s17", "s18", "s19", "s20", "s21", "s22", "s23", "memory");
#else
            a0 = a0 + wp[0] * xi;
            a1 = a1 + wp[1] * xi;
            a2 = a2 + wp[2] * xi;
            a3 = a3 + wp[3] * xi;
            a4 = a4 + wp[4] * xi;
            a5 = a5 + wp[5] * xi;
            a6 = a6 + wp[6] * xi;
            a7 = a7 + wp[7] * xi;
            wp += 8;
#endif
        }
        y[0] = a0;
        y[1] = a1;
        y[2] = a2;
        y[3] = a3;
        y[4] = a4;
        y[5] = a5;
        y[6] = a6;
        y[7] = a7;
        b += 8;
        y += 8;
    }
}
#endif

#define NB(n) (((n) + PROTO_BLOCK - 1u) / PROTO_BLOCK)

int32_t rpod_proto_step(const float in[RPOD_PROTO_N_IN], float out[RPOD_PROTO_N_OUT])
{
    float b0[NB(130u) * PROTO_BLOCK];
    float b2[NB(130u) * PROTO_BLOCK];
    uint8_t m1;
    int32_t status;
    int ok = 1;
    size_t i;

    if (out == NULL) {
        return RPOD_POLICY_ERR_NULL;
    }
    if (in == NULL) {
        for (i = 0u; i < 6u; ++i) {
            out[i] = 0.0f;
        }
        return RPOD_POLICY_ERR_NULL;
    }
    if (rpod_mlp_all_finite_f(13u, in) == 0) {
        for (i = 0u; i < 6u; ++i) {
            out[i] = 0.0f;
        }
        return RPOD_POLICY_ERR_NONFINITE_INPUT;
    }
    status = (rpod_mlp_in_box_f(13u, in, k_env_lo, k_env_hi) != 0) ? RPOD_POLICY_OK : RPOD_POLICY_WARN_ENVELOPE;

    /* Dense 1 (hemisphere test q . q_ref), 13 -> 1 */
    proto_dense_f(13u, NB(1u), in, kp_l1_w, kp_l1_b, b0);
    ok &= rpod_mlp_all_finite_f(1u, b0);
    m1 = (uint8_t)(b0[0] < 0.0f);
    /* flip, (x - mean) / std, clip: as generated */
    for (i = 0u; i < 13u; ++i) {
        b0[i] = in[i] * k_c0[i];
    }
    for (i = 0u; i < 13u; ++i) {
        b0[i] = (m1 != 0u) ? b0[i] : in[i];
    }
    for (i = 0u; i < 13u; ++i) {
        b0[i] = b0[i] - k_c1[i];
    }
    for (i = 0u; i < 13u; ++i) {
        b0[i] = b0[i] / k_c2[i];
    }
    rpod_mlp_clip_vec_f(13u, -10.0f, 10.0f, b0, b0);
    ok &= rpod_mlp_all_finite_f(13u, b0);
    /* Dense 2, 13 -> 130, tanh */
    proto_dense_f(13u, NB(130u), b0, kp_l2_w, kp_l2_b, b2);
    ok &= rpod_mlp_all_finite_f(130u, b2);
    rpod_mlp_tanh_vec_f(130u, b2, b2);
    /* Dense 3, 130 -> 88, tanh */
    proto_dense_f(130u, NB(88u), b2, kp_l3_w, kp_l3_b, b0);
    ok &= rpod_mlp_all_finite_f(88u, b0);
    rpod_mlp_tanh_vec_f(88u, b0, b0);
    /* Dense 4, 88 -> 60, tanh */
    proto_dense_f(88u, NB(60u), b0, kp_l4_w, kp_l4_b, b2);
    ok &= rpod_mlp_all_finite_f(60u, b2);
    rpod_mlp_tanh_vec_f(60u, b2, b2);
    /* Dense 5, 60 -> 6 */
    proto_dense_f(60u, NB(6u), b2, kp_l5_w, kp_l5_b, b0);
    ok &= rpod_mlp_all_finite_f(6u, b0);
    rpod_mlp_clip_vec_f(6u, -1.0f, 1.0f, b0, b0);
    for (i = 0u; i < 6u; ++i) {
        b0[i] = b0[i] * k_c3[i];
    }
    ok &= rpod_mlp_all_finite_f(6u, b0);
    for (i = 0u; i < 6u; ++i) {
        out[i] = (ok != 0) ? b0[i] : 0.0f;
    }
    return (ok != 0) ? status : RPOD_POLICY_ERR_NONFINITE_OUTPUT;
}
