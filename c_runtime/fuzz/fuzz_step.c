/*
 * fuzz_step.c: libFuzzer harness for a generated rpod controller (test code, not flight code).
 *
 * Build (clang): -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all and
 *   -DFUZZ_HEADER='"rpod_policy.h"' -DFUZZ_STEP=rpod_policy_step -DFUZZ_N_IN=13 -DFUZZ_N_OUT=6
 *   -DFUZZ_LIMITS='{790.8f, ...}'   (per-output saturation limits; omit to skip that check)
 *
 * The first byte picks how the rest becomes an input vector: raw IEEE-754 bit patterns (NaN, +-Inf,
 * denormals, 1e38 ...) or 16-bit fixed-point values of plausible magnitude. Every call must satisfy the
 * header's contract, or the harness traps and libFuzzer reports the input:
 *   - status is one of OK (0), WARN_ENVELOPE (1), ERR_NONFINITE_INPUT (-1), ERR_NONFINITE_OUTPUT (-2);
 *   - any non-finite input gives ERR_NONFINITE_INPUT; any error leaves every output exactly 0;
 *   - a valid status gives finite outputs within the saturation limits;
 *   - the same input gives the same bits again, and in-place evaluation (in == out) gives them too.
 */
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include FUZZ_HEADER

#define CHECK(c) do { if (!(c)) { __builtin_trap(); } } while (0)

static int is_finite(float v)
{
    return (v == v) && (v <= 3.40282347e38f) && (v >= -3.40282347e38f);
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    float in[FUZZ_N_IN];
    float out[FUZZ_N_OUT];
    float again[FUZZ_N_OUT];
    float inplace[(FUZZ_N_IN > FUZZ_N_OUT) ? FUZZ_N_IN : FUZZ_N_OUT];
    size_t i;
    int any_nonfinite = 0;
    int32_t s, s2, s3;

    if (size < 1u) {
        return 0;
    }
    memset(in, 0, sizeof in);
    if ((data[0] & 1u) == 0u) {
        size_t n = (size - 1u) < sizeof in ? (size - 1u) : sizeof in;
        memcpy(in, data + 1, n);
    } else {
        for (i = 0; i < FUZZ_N_IN && 1u + 2u * i + 1u < size; i++) {
            int16_t q;
            memcpy(&q, data + 1u + 2u * i, sizeof q);
            in[i] = (float)q / ((data[0] & 2u) ? 1000.0f : 30.0f);
        }
    }
    for (i = 0; i < FUZZ_N_IN; i++) {
        any_nonfinite |= !is_finite(in[i]);
    }

    s = FUZZ_STEP(in, out);
    CHECK(s == 0 || s == 1 || s == -1 || s == -2);
    if (any_nonfinite) {
        CHECK(s == -1);
    }
    for (i = 0; i < FUZZ_N_OUT; i++) {
        if (s < 0) {
            CHECK(out[i] == 0.0f);
        } else {
            CHECK(is_finite(out[i]));
        }
    }
#ifdef FUZZ_LIMITS
    if (s >= 0) {
        static const float limit[FUZZ_N_OUT] = FUZZ_LIMITS;
        for (i = 0; i < FUZZ_N_OUT; i++) {
            CHECK(out[i] <= limit[i] && out[i] >= -limit[i]);
        }
    }
#endif
    s2 = FUZZ_STEP(in, again);
    CHECK(s2 == s && memcmp(out, again, sizeof out) == 0);
    memset(inplace, 0, sizeof inplace);
    memcpy(inplace, in, sizeof in);
    s3 = FUZZ_STEP(inplace, inplace);
    CHECK(s3 == s && memcmp(out, inplace, sizeof out) == 0);
    return 0;
}
