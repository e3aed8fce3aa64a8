/* C reference loops for bench/: the floor our Python/numpy paths are measured against.
 * Compiled by the bench with the system gcc -O2 into a shared library, called via ctypes on
 * the same model and data. Row-major arrays. P <= 8.
 *
 * kf_full:  the Kalman filter step of (2.4) with its Riccati each step (what filterpy does).
 * kf_fixed: the steady-state filter x_k = F x_k-1 + K y_k (the fast path's steady part).
 * kf_scalar: kf_full written out for N = P = 1 (the 8.6 ns/step loop of the issue).
 * mc_full / mc_fixed / mc_scalar: a serial Monte Carlo loop, one run after another, each run filtered
 *           as above and its W^m (2.7) accumulated over k = 1..T-1.
 * mc_sim_scalar: the scalar plant simulated from given noise and filtered in one loop.
 */
#include <math.h>
#include <string.h>

static inline __attribute__((always_inline))
void matmul(int n, int m, int p, const double *a, const double *b, double *c)
{ /* c (n x p) = a (n x m) b (m x p) */
    for (int i = 0; i < n; i++)
        for (int j = 0; j < p; j++) {
            double s = 0.0;
            for (int k = 0; k < m; k++) s += a[i * m + k] * b[k * p + j];
            c[i * p + j] = s;
        }
}

static inline __attribute__((always_inline))
int chol_inv(int p, const double *s, double *inv)
{ /* inverse of a symmetric positive definite p x p matrix via Cholesky */
    double L[64], Li[64];
    if (p == 1) {
        if (s[0] <= 0) return -1;
        inv[0] = 1.0 / s[0];
        return 0;
    }
    memset(L, 0, sizeof L);
    memset(Li, 0, sizeof Li);
    for (int i = 0; i < p; i++)
        for (int j = 0; j <= i; j++) {
            double v = s[i * p + j];
            for (int k = 0; k < j; k++) v -= L[i * p + k] * L[j * p + k];
            if (i == j) {
                if (v <= 0) return -1;
                L[i * p + i] = sqrt(v);
            } else {
                L[i * p + j] = v / L[j * p + j];
            }
        }
    for (int i = 0; i < p; i++) {
        Li[i * p + i] = 1.0 / L[i * p + i];
        for (int j = 0; j < i; j++) {
            double v = 0.0;
            for (int k = j; k < i; k++) v -= L[i * p + k] * Li[k * p + j];
            Li[i * p + j] = v / L[i * p + i];
        }
    }
    for (int i = 0; i < p; i++)
        for (int j = 0; j < p; j++) {
            double v = 0.0;
            for (int k = (i > j ? i : j); k < p; k++) v += Li[k * p + i] * Li[k * p + j];
            inv[i * p + j] = v;
        }
    return 0;
}

static inline __attribute__((always_inline))
int kf_full_n(int T, int N, int P, const double *A, const double *BBt, const double *C,
              const double *DDt, const double *x0, const double *P0, const double *Y,
              double *X)
{
    double x[64], Pm[512], xp[64], Pp[512], tmp[512], PCt[512], S[64], Si[64],
        K[512], nu[8], At[512];
    if (N > 16 || P > 8) return -2;
    for (int i = 0; i < N; i++)
        for (int j = 0; j < N; j++) At[j * N + i] = A[i * N + j];
    memcpy(x, x0, N * sizeof(double));
    memcpy(Pm, P0, N * N * sizeof(double));
    for (int k = 0; k < T; k++) {
        if (k > 0) {
            matmul(N, N, 1, A, x, xp);
            matmul(N, N, N, A, Pm, tmp);
            matmul(N, N, N, tmp, At, Pp);
            for (int i = 0; i < N * N; i++) Pp[i] += BBt[i];
        } else {
            memcpy(xp, x, N * sizeof(double));
            memcpy(Pp, Pm, N * N * sizeof(double));
        }
        /* PCt = Pp C' (N x P); S = C PCt + DD' */
        for (int i = 0; i < N; i++)
            for (int j = 0; j < P; j++) {
                double s = 0.0;
                for (int l = 0; l < N; l++) s += Pp[i * N + l] * C[j * N + l];
                PCt[i * P + j] = s;
            }
        matmul(P, N, P, C, PCt, S);
        for (int i = 0; i < P * P; i++) S[i] += DDt[i];
        if (chol_inv(P, S, Si)) return k + 1;
        matmul(N, P, P, PCt, Si, K);
        for (int j = 0; j < P; j++) {
            double s = Y[k * P + j];
            for (int l = 0; l < N; l++) s -= C[j * N + l] * xp[l];
            nu[j] = s;
        }
        for (int i = 0; i < N; i++) {
            double s = xp[i];
            for (int j = 0; j < P; j++) s += K[i * P + j] * nu[j];
            x[i] = s;
            X[k * N + i] = s;
        }
        /* P = (I - K C) Pp = Pp - K (C Pp) = Pp - K PCt' */
        for (int i = 0; i < N; i++)
            for (int j = 0; j < N; j++) {
                double s = Pp[i * N + j];
                for (int l = 0; l < P; l++) s -= K[i * P + l] * PCt[j * P + l];
                Pm[i * N + j] = s;
            }
    }
    return 0;
}

/* Specialised copies for the benched sizes (constant N, P: the compiler unrolls them), and
 * the generic one for the rest. */
int kf_full(int T, int N, int P, const double *A, const double *BBt, const double *C,
            const double *DDt, const double *x0, const double *P0, const double *Y, double *X)
{
#define KF_CASE(n, p) \
    if (N == n && P == p) return kf_full_n(T, n, p, A, BBt, C, DDt, x0, P0, Y, X);
    KF_CASE(1, 1) KF_CASE(1, 3) KF_CASE(2, 1) KF_CASE(2, 3) KF_CASE(6, 1) KF_CASE(6, 3)
#undef KF_CASE
    return kf_full_n(T, N, P, A, BBt, C, DDt, x0, P0, Y, X);
}

static inline __attribute__((always_inline))
void kf_fixed_n(int T, int N, int P, const double *F, const double *K, const double *x0,
              const double *Y, double *X)
{
    double x[64], xn[64];
    memcpy(x, x0, N * sizeof(double));
    for (int k = 0; k < T; k++) {
        for (int i = 0; i < N; i++) {
            double s = 0.0;
            for (int l = 0; l < N; l++) s += F[i * N + l] * x[l];
            for (int j = 0; j < P; j++) s += K[i * P + j] * Y[k * P + j];
            xn[i] = s;
        }
        memcpy(x, xn, N * sizeof(double));
        memcpy(X + (long)k * N, x, N * sizeof(double));
    }
}

void kf_fixed(int T, int N, int P, const double *F, const double *K, const double *x0,
              const double *Y, double *X)
{
#define FX_CASE(n, p) \
    if (N == n && P == p) { kf_fixed_n(T, n, p, F, K, x0, Y, X); return; }
    FX_CASE(1, 1) FX_CASE(1, 3) FX_CASE(2, 1) FX_CASE(2, 3) FX_CASE(6, 1) FX_CASE(6, 3)
#undef FX_CASE
    kf_fixed_n(T, N, P, F, K, x0, Y, X);
}

static double wm_of(int T, int N, const double *Xt, const double *Xh)
{
    double s = 0.0;
    for (int k = 1; k < T; k++)
        for (int i = 0; i < N; i++) {
            double e = Xt[(long)k * N + i] - Xh[(long)k * N + i];
            s += e * e;
        }
    return s / (T - 1);
}

int mc_full(int R, int T, int N, int P, const double *A, const double *BBt, const double *C,
            const double *DDt, const double *x0, const double *P0, const double *Y,
            const double *Xt, double *work, double *wm)
{ /* Y (R, T, P), Xt (R, T, N) true states, work (T, N) */
    for (int r = 0; r < R; r++) {
        int rc = kf_full(T, N, P, A, BBt, C, DDt, x0, P0, Y + (long)r * T * P, work);
        if (rc) return rc;
        wm[r] = wm_of(T, N, Xt + (long)r * T * N, work);
    }
    return 0;
}

void mc_fixed(int R, int T, int N, int P, const double *F, const double *K, const double *x0,
              const double *Y, const double *Xt, double *work, double *wm)
{
    for (int r = 0; r < R; r++) {
        kf_fixed(T, N, P, F, K, x0, Y + (long)r * T * P, work);
        wm[r] = wm_of(T, N, Xt + (long)r * T * N, work);
    }
}

void kf_scalar(int T, double a, double bb, double c, double dd, double x0, double p0,
               const double *Y, double *X)
{
    double x = x0, p = p0;
    for (int k = 0; k < T; k++) {
        double xp = x, pp = p;
        if (k > 0) {
            xp = a * x;
            pp = a * p * a + bb;
        }
        double s = c * pp * c + dd;
        double kk = pp * c / s;
        x = xp + kk * (Y[k] - c * xp);
        p = (1.0 - kk * c) * pp;
        X[k] = x;
    }
}

void mc_scalar(int R, int T, double a, double bb, double c, double dd, double x0, double p0,
               const double *Y, const double *Xt, double *work, double *wm)
{
    for (int r = 0; r < R; r++) {
        kf_scalar(T, a, bb, c, dd, x0, p0, Y + (long)r * T, work);
        wm[r] = wm_of(T, 1, Xt + (long)r * T, work);
    }
}

/* mc_sim_scalar: the scalar plant (2.1) simulated from pre-drawn noise and filtered in the
 * same loop, one run after another (the C peer of montecarlo's fused N = 1 path): noise
 * (R, T, 2) holds v_k, w_k+1 per step as draw_noise orders them; y_k = c x_k + d v_k, the
 * steady-gain filter x^_k = f x^_k-1 + g y_k, W^m (2.7) over k = 1..T-1, x_k+1 = a x_k + b w_k+1.
 */
void mc_sim_scalar(int R, int T, double a, double b, double c, double d, double f, double g,
                   const double *noise, double *wm)
{
    for (int r = 0; r < R; r++) {
        const double *e = noise + (long)r * T * 2;
        double x = 0.0, xh = 0.0, s = 0.0;
        for (int k = 0; k < T; k++) {
            double y = c * x + d * e[2 * k];
            xh = f * xh + g * y;
            if (k > 0) {
                double er = x - xh;
                s += er * er;
            }
            x = a * x + b * e[2 * k + 1];
        }
        wm[r] = s / (T - 1);
    }
}
