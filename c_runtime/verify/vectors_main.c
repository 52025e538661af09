/*
 * vectors_main.c: replays test vectors through a generated controller (test code, not flight code).
 * Used by `make verify-c` (rpod.sil.verify_c) for the coverage, sanitizer and valgrind runs.
 *
 * Build-time parameters: VC_HEADER ("rpod_policy.h"), VC_STEP (rpod_policy_step), VC_N_IN, VC_N_OUT,
 * VC_REAL (float or double).
 *
 * stdin:  records of VC_N_IN reals (native byte order), until end of file.
 * stdout: per record, int32 status then VC_N_OUT reals; then three more records for the NULL-pointer
 *         calls step(NULL, out), step(in, NULL), step(NULL, NULL) (out is all zero where it was NULL).
 *
 * Each input lives in its own heap block of exactly VC_N_IN reals, and each output in one of VC_N_OUT,
 * so that a read or write past either end is seen by AddressSanitizer and by valgrind's memcheck.
 * Exit status 0, or 2 on a short read or a failed allocation.
 */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include VC_HEADER

static int emit(int32_t status, const VC_REAL *out)
{
    VC_REAL zero[VC_N_OUT];
    memset(zero, 0, sizeof zero);
    if (fwrite(&status, sizeof status, 1u, stdout) != 1u) {
        return 2;
    }
    if (fwrite(out != NULL ? out : zero, sizeof(VC_REAL), VC_N_OUT, stdout) != VC_N_OUT) {
        return 2;
    }
    return 0;
}

int main(void)
{
    VC_REAL *in = malloc(sizeof(VC_REAL) * VC_N_IN);
    VC_REAL *out = malloc(sizeof(VC_REAL) * VC_N_OUT);
    size_t got;
    int rc = 0;
    if (in == NULL || out == NULL) {
        return 2;
    }
    for (;;) {
        got = fread(in, sizeof(VC_REAL), VC_N_IN, stdin);
        if (got == 0u) {
            break;
        }
        if (got != VC_N_IN) {
            fprintf(stderr, "vectors_main: short record (%zu of %d values)\n", got, VC_N_IN);
            rc = 2;
            break;
        }
        /* outputs start as garbage (not zero): an output the step forgets to write shows as wrong */
        memset(out, 0x7B, sizeof(VC_REAL) * VC_N_OUT);
        rc |= emit(VC_STEP(in, out), out);
    }
    memset(in, 0, sizeof(VC_REAL) * VC_N_IN);
    memset(out, 0x7B, sizeof(VC_REAL) * VC_N_OUT);
    rc |= emit(VC_STEP(NULL, out), out);
    rc |= emit(VC_STEP(in, NULL), NULL);
    rc |= emit(VC_STEP(NULL, NULL), NULL);
    free(in);
    free(out);
    return rc;
}
