/* Python's round(float(v), ndigits) for every element: ldpd.teacher.vectorised.pyround's
 * numpy arithmetic, operation for operation (built with -ffp-contract=off by ldpd.native), so
 * the same bits in one call instead of ~30 numpy calls. s = 10.0 ** ndigits. */
#include <math.h>
#include <stdint.h>

#define SPLIT 134217729.0 /* 2**27 + 1 (Veltkamp split) */

void ldpd_pyround(const double *x, double *out, int64_t n, double s)
{
    double c2 = SPLIT * s;
    double sh = c2 - (c2 - s);
    double sl = s - sh;
    for (int64_t i = 0; i < n; i++) {
        double v = x[i];
        double ax = fabs(v);
        double p = ax * s;
        if (!isfinite(v) || !(fabs(p) < 4503599627370496.0)) { /* 2**52 */
            out[i] = v;
            continue;
        }
        double c = SPLIT * ax;
        double xh = c - (c - ax);
        double xl = ax - xh;
        double e = ((xh * sh - p) + xh * sl + xl * sh) + xl * sl; /* |x| * s == p + e exactly */
        double k = floor(p);
        double t = (p - k) - 0.5;
        int up = (t > 0) || ((t == 0) && ((e > 0) || ((e == 0) && (fmod(k, 2.0) != 0))));
        out[i] = copysign((k + (up ? 1.0 : 0.0)) / s, v);
    }
}
