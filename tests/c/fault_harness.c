/* Fault-injection harness for a generated solver, compiled by tests/test_faults.py with the
 * solver's sources (and with -fsanitize=address,undefined).  "solver" / "SOLVER" are replaced
 * by the solver's name.  Every fault must give its status and a finite, admissible command, and
 * the solver must keep working afterwards.  Prints "cases N failed M". */
#include "solver_nmpc.h"
#include "solver_casadi.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define NX SOLVER_NX
#define NU SOLVER_NU
#define NY SOLVER_NY
#define N SOLVER_N
#define NSLOT SOLVER_NSLOT

static int cases = 0, failed = 0;
static double yref[(N + 1) * NY];
static double slots[N * NSLOT + 1];

static void expect(int got, int want, const char *what, const double *u0)
{
    int i, ok = got == want;
    ++cases;
    if (u0)
        for (i = 0; i < NU; ++i)
            if (!isfinite(u0[i]) || u0[i] < -1e-12 || u0[i] > 1.0 + 1e-12)
                ok = 0;
    if (!ok) {
        ++failed;
        printf("FAIL %s: status %d (%s), expected %d (%s)\n", what, got, solver_nmpc_status_string(got), want,
               solver_nmpc_status_string(want));
    }
}

static void hover_reference(double z)
{
    int k;
    memset(yref, 0, sizeof(yref));
    for (k = 0; k <= N; ++k) {
        yref[k * NY + 2] = z;
        yref[k * NY + 3] = 1.0;
        {
            int i;
            for (i = 0; i < NU; ++i)
                yref[k * NY + NX + i] = 0.12;
        }
    }
}

static void zero_slots(solver_nmpc_t *s)
{
    memset(slots, 0, sizeof(slots));
#if NSLOT > 0
    {
        double z[N * SOLVER_NIN];
        int k;
        solver_nmpc_features(s, z);
        for (k = 0; k < N; ++k)
            memcpy(slots + k * NSLOT + SOLVER_SLOT_ZBAR, z + k * SOLVER_NIN, sizeof(double) * SOLVER_NIN);
    }
#else
    (void)s;
#endif
}

static int good_step(solver_nmpc_t *s, const double *x, double *u0)
{
    int st;
    solver_nmpc_set_reference(s, yref);
    zero_slots(s);
    if (NSLOT > 0)
        solver_nmpc_set_residual(s, slots);
    st = solver_nmpc_prepare(s);
    if (st != SOLVER_OK)
        return st;
    return solver_nmpc_feedback(s, x, u0);
}

int main(void)
{
    solver_nmpc_t *s = NULL;
    double x[NX] = {0}, xn[NX], bad[NX], u0[NU];
    int t, i;
    unsigned seed = 12345u;
    x[3] = 1.0;
    expect(solver_nmpc_create(NULL), SOLVER_BAD_ARGUMENT, "create(NULL)", NULL);
    expect(solver_nmpc_create(&s), SOLVER_OK, "create", NULL);
    hover_reference(1.0);
    solver_nmpc_reset(s, x);

    /* NULL arguments */
    expect(solver_nmpc_prepare(NULL), SOLVER_BAD_ARGUMENT, "prepare(NULL)", NULL);
    expect(solver_nmpc_feedback(NULL, x, u0), SOLVER_BAD_ARGUMENT, "feedback(NULL)", NULL);
    expect(solver_nmpc_feedback(s, NULL, u0), SOLVER_BAD_ARGUMENT, "feedback(x0 NULL)", u0);
    expect(solver_nmpc_set_reference(s, NULL), SOLVER_BAD_ARGUMENT, "set_reference(NULL)", NULL);
    expect(solver_nmpc_shift(NULL), SOLVER_BAD_ARGUMENT, "shift(NULL)", NULL);
    /* feedback before prepare */
    expect(solver_nmpc_feedback(s, x, u0), SOLVER_NOT_PREPARED, "feedback before prepare", u0);
    /* non-finite and malformed states */
    memcpy(bad, x, sizeof(x));
    bad[8] = NAN;
    solver_nmpc_prepare(s);
    expect(solver_nmpc_feedback(s, bad, u0), SOLVER_NONFINITE_INPUT, "x0 NaN", u0);
    bad[8] = INFINITY;
    solver_nmpc_prepare(s);
    expect(solver_nmpc_feedback(s, bad, u0), SOLVER_NONFINITE_INPUT, "x0 Inf", u0);
    memcpy(bad, x, sizeof(x));
    bad[3] = 1.3;
    solver_nmpc_prepare(s);
    expect(solver_nmpc_feedback(s, bad, u0), SOLVER_BAD_QUATERNION, "quaternion norm 1.3", u0);
    bad[3] = 0.0;
    solver_nmpc_prepare(s);
    expect(solver_nmpc_feedback(s, bad, u0), SOLVER_BAD_QUATERNION, "quaternion zero", u0);
    /* non-finite reference */
    yref[5] = NAN;
    expect(solver_nmpc_set_reference(s, yref), SOLVER_NONFINITE_INPUT, "reference NaN", NULL);
    hover_reference(1.0);
#if NSLOT > 0
    /* non-finite slots, copied or written in place */
    zero_slots(s);
    slots[SOLVER_SLOT_GBAR] = NAN;
    expect(solver_nmpc_set_residual(s, slots), SOLVER_NONFINITE_SLOTS, "slots NaN (set_residual)", NULL);
    solver_nmpc_residual_buffer(s)[(N - 1) * NSLOT + SOLVER_SLOT_J] = INFINITY;
    expect(solver_nmpc_prepare(s), SOLVER_NONFINITE_SLOTS, "slots Inf (in place)", NULL);
    expect(solver_nmpc_feedback(s, x, u0), SOLVER_NOT_PREPARED, "feedback after failed prepare", u0);
    /* huge but finite slots: the linearisation overflows */
    zero_slots(s);
    for (i = 0; i < N * NSLOT; ++i)
        slots[i] = (i % NSLOT) >= SOLVER_SLOT_GBAR ? 1e300 : slots[i];
    solver_nmpc_set_reference(s, yref);
    solver_nmpc_set_residual(s, slots);
    t = solver_nmpc_prepare(s);
    if (t == SOLVER_OK)
        t = solver_nmpc_feedback(s, x, u0);
    else
        solver_nmpc_feedback(s, x, u0);
    expect(t != SOLVER_OK ? t : -1, t != SOLVER_OK ? t : 0, "overflowing slots give a non-OK status", u0);
#endif
    /* recovery: the solver works again */
    solver_nmpc_reset(s, x);
    expect(good_step(s, x, u0), SOLVER_OK, "good step after faults", u0);

    /* closed loop with random state kicks: every step OK, commands admissible */
    printf("faults %d failed %d\n", cases, failed);
    for (t = 0; t < 300; ++t) {
        int st = good_step(s, x, u0);
        expect(st, SOLVER_OK, "closed-loop step", u0);
        solver_casadi_dyn(x, u0, slots, xn);
        for (i = 0; i < NX; ++i) {
            seed = seed * 1103515245u + 12345u;
            xn[i] += (i >= 7 ? 0.05 : 0.0) * (((seed >> 8) & 0xffff) / 65535.0 - 0.5);
        }
        {
            const double qn = sqrt(xn[3] * xn[3] + xn[4] * xn[4] + xn[5] * xn[5] + xn[6] * xn[6]);
            for (i = 3; i < 7; ++i)
                xn[i] /= qn;
        }
        memcpy(x, xn, sizeof(x));
        solver_nmpc_shift(s);
    }
    solver_nmpc_free(s);
    solver_nmpc_free(NULL);
    printf("cases %d failed %d (faults and 300 closed-loop steps), final z %.4f\n", cases, failed, x[2]);
    return failed ? 1 : 0;
}
