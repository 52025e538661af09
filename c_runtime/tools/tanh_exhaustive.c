/*
 * Exhaustive accuracy check of rpod_mlp_tanh_f / rpod_mlp_sigmoid_f: every
 * non-negative finite float (the approximation is odd by construction, the
 * sign is a select) against libm's double-precision tanh, whose own error
 * (< 1 ulp of double) is far below what is measured here.  A tool, not flight
 * code: it links libm.
 *
 *   cc -std=c99 -O2 -ffp-contract=off -I.. tanh_exhaustive.c -lm -o tanh_exhaustive
 *   ./tanh_exhaustive     # prints JSON
 */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>

#include "rpod_mlp.h"

int main(void)
{
    uint32_t bits;
    double worst = 0.0, worst_x = 0.0, worst_sig = 0.0, worst_sig_x = 0.0;
    int odd_ok = 1, range_ok = 1;
    for (bits = 0u; bits < 0x7f800000u; ++bits) {
        float x, y, s;
        double e;
        memcpy(&x, &bits, sizeof x);
        y = rpod_mlp_tanh_f(x);
        e = fabs((double)y - tanh((double)x));
        if (e > worst) { worst = e; worst_x = (double)x; }
        if (rpod_mlp_tanh_f(-x) != -y) { odd_ok = 0; }
        if (y > 1.0f || y < 0.0f) { range_ok = 0; }
        s = rpod_mlp_sigmoid_f(x);
        e = fabs((double)s - 1.0 / (1.0 + exp(-(double)x)));
        if (e > worst_sig) { worst_sig = e; worst_sig_x = (double)x; }
        s = rpod_mlp_sigmoid_f(-x);
        e = fabs((double)s - 1.0 / (1.0 + exp((double)x)));
        if (e > worst_sig) { worst_sig = e; worst_sig_x = -(double)x; }
    }
    printf("{\"tanh_f_max_abs_err\": %.6e, \"at\": %.9g, \"odd\": %d, \"in_range\": %d, "
           "\"sigmoid_f_max_abs_err\": %.6e, \"sigmoid_at\": %.9g, "
           "\"nan_in_nan_out\": %d}\n",
           worst, worst_x, odd_ok, range_ok, worst_sig, worst_sig_x,
           rpod_mlp_tanh_f(NAN) != rpod_mlp_tanh_f(NAN));
    return 0;
}
