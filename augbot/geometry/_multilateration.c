/* multilateration.py's range solvers (solve_2d_python, solve_3d_python and their costs),
 * compiled.
 *
 * The same operations in the same order as the Python, so the same result to the last bit:
 * IEEE doubles, each product and sum rounded on its own (built with -ffp-contract=off: no fused
 * multiply-add; -fno-builtin: (x - ax) ** 2 is libm's pow, as Python's float ** calls it, not
 * x * x), the same libm sqrt. Where Python's float arithmetic raises (** overflowing, a division
 * by zero, the square root of a negative number), this raises the same exception; where the
 * Python raises NoFix, this returns its reason, a string, for the caller to raise.
 *
 * One Gauss–Newton loop with step halving (solve) serves both; what differs is the cost
 * (cost_2d, cost_3d) and the step from the normal equations (step_2d, step_3d).
 *
 * solve_2d(rows, x, y, max_iterations, robust, converged_step, small_step, max_halvings):
 * rows a sequence of (ax, ay, dz2, r) sequences. solve_3d(rows, x, y, z, max_iterations,
 * robust, has_prior, height, weight, converged_step, small_step, max_halvings): rows of
 * (ax, ay, az, r). Each returns (x, y, z, unit, iterations, cost) (z 0.0 in 2D), unit the
 * 9-tuple of the fix's covariance per unit range variance, or the NoFix reason.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#include "_python_float.h"

/* x ** 2 as Python computes it (libm's pow, not x * x). */
static int squared(double x, double *out) { return checked_pow(x, 2.0, out); }

/* _loss: the Huber loss of residual e at threshold c. */
static double loss(double e, double c) {
    double a = fabs(e);
    return a <= c ? e * e : 2.0 * c * a - c * c;
}

/* _weight: the Huber weight of residual e at threshold c. */
static int weight(double e, double c, double *out) {
    double a = fabs(e);
    if (a <= c) {
        *out = 1.0;
        return 0;
    }
    return divide(c, a, out);
}

/* One solve's fixed inputs: the rows (4 doubles each), the Huber threshold (INFINITY: plain),
 * and in 3D the z prior. */
typedef struct {
    const double *rows;
    Py_ssize_t n;
    double robust;
    int dims;
    int has_prior;
    double height, weight_z;
} Problem;

/* _cost_2d: the sum of squared (or Huber) residuals at (x, y). */
static int cost_2d(const Problem *pb, const double *pos, double *out) {
    double total = 0.0, x = pos[0], y = pos[1], c = pb->robust;
    for (Py_ssize_t i = 0; i < pb->n; i++) {
        const double *row = pb->rows + 4 * i;
        double sx, sy, d, e;
        if (squared(x - row[0], &sx) < 0 || squared(y - row[1], &sy) < 0 ||
            checked_sqrt(sx + sy + row[2], &d) < 0)
            return -1;
        e = row[3] - d;
        total += c == INFINITY ? e * e : loss(e, c);
    }
    *out = total;
    return 0;
}

/* _cost_3d: the sum of squared (or Huber) residuals at (x, y, z), the z prior's term added. */
static int cost_3d(const Problem *pb, const double *pos, double *out) {
    double total = 0.0, x = pos[0], y = pos[1], z = pos[2], c = pb->robust;
    for (Py_ssize_t i = 0; i < pb->n; i++) {
        const double *row = pb->rows + 4 * i;
        double sx, sy, sz, d, e;
        if (squared(x - row[0], &sx) < 0 || squared(y - row[1], &sy) < 0 ||
            squared(z - row[2], &sz) < 0 || checked_sqrt(sx + sy + sz, &d) < 0)
            return -1;
        e = row[3] - d;
        total += c == INFINITY ? e * e : loss(e, c);
    }
    if (pb->has_prior) {
        double sq;
        if (squared(pb->height - z, &sq) < 0)
            return -1;
        total += pb->weight_z * sq;
    }
    *out = total;
    return 0;
}

static int cost(const Problem *pb, const double *pos, double *out) {
    return pb->dims == 2 ? cost_2d(pb, pos, out) : cost_3d(pb, pos, out);
}

/* solve_2d_python's step at pos: the normal equations written out for x, y. 0 with the step
 * and the unit covariance, 1 singular, -1 with an exception set. */
static int step_2d(const Problem *pb, const double *pos, double *step, double *unit) {
    double a11 = 0.0, a12 = 0.0, a22 = 0.0, b1 = 0.0, b2 = 0.0, robust = pb->robust;
    for (Py_ssize_t i = 0; i < pb->n; i++) {
        const double *row = pb->rows + 4 * i;
        double dx = pos[0] - row[0], dy = pos[1] - row[1], d, jx, jy, e, w;
        if (checked_sqrt(dx * dx + dy * dy + row[2], &d) < 0)
            return -1;
        d = 1e-9 > d ? 1e-9 : d; /* max(d, 1e-9): d itself unless 1e-9 is greater */
        if (divide(dx, d, &jx) < 0 || divide(dy, d, &jy) < 0)
            return -1;
        e = row[3] - d;
        if (robust != INFINITY) {
            if (weight(e, robust, &w) < 0)
                return -1;
            a11 += w * jx * jx;
            a12 += w * jx * jy;
            a22 += w * jy * jy;
            b1 += w * jx * e;
            b2 += w * jy * e;
        } else {
            a11 += jx * jx;
            a12 += jx * jy;
            a22 += jy * jy;
            b1 += jx * e;
            b2 += jy * e;
        }
    }
    double det = a11 * a22 - a12 * a12, spread;
    if (squared(a11 + a22, &spread) < 0)
        return -1;
    if (det <= 1e-9 * spread)
        return 1;
    if (divide(a22 * b1 - a12 * b2, det, &step[0]) < 0 ||
        divide(a11 * b2 - a12 * b1, det, &step[1]) < 0 || divide(a22, det, &unit[0]) < 0 ||
        divide(-a12, det, &unit[1]) < 0 || divide(-a12, det, &unit[3]) < 0 ||
        divide(a11, det, &unit[4]) < 0)
        return -1;
    unit[2] = unit[5] = unit[6] = unit[7] = unit[8] = 0.0;
    return 0;
}

/* _det3 of the row-major 3×3 m. */
static double det3(const double *m) {
    return m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6]) +
           m[2] * (m[3] * m[7] - m[4] * m[6]);
}

/* _inverse3: 0, or 1 for singular (NoFix), or -1 with an exception set. */
static int inverse3(const double *m, double *out) {
    double det = det3(m), scale = m[0] + m[4] + m[8], cube;
    if (checked_pow(scale, 3.0, &cube) < 0)
        return -1;
    if (fabs(det) <= 1e-12 * cube)
        return 1;
    double a = m[0], b = m[1], c = m[2], d = m[3], e = m[4], f = m[5], g = m[6], h = m[7],
           i = m[8];
    if (divide(e * i - f * h, det, &out[0]) < 0 || divide(c * h - b * i, det, &out[1]) < 0 ||
        divide(b * f - c * e, det, &out[2]) < 0 || divide(f * g - d * i, det, &out[3]) < 0 ||
        divide(a * i - c * g, det, &out[4]) < 0 || divide(c * d - a * f, det, &out[5]) < 0 ||
        divide(d * h - e * g, det, &out[6]) < 0 || divide(b * g - a * h, det, &out[7]) < 0 ||
        divide(a * e - b * d, det, &out[8]) < 0)
        return -1;
    return 0;
}

/* solve_3d_python's step at pos: the normal equations (the prior's row first), inverted. */
static int step_3d(const Problem *pb, const double *pos, double *step, double *unit) {
    double m[9] = {0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0}, g[3] = {0.0, 0.0, 0.0};
    if (pb->has_prior) {
        m[8] = pb->weight_z;
        g[2] = pb->weight_z * (pb->height - pos[2]);
    }
    for (Py_ssize_t i = 0; i < pb->n; i++) {
        const double *row = pb->rows + 4 * i;
        double dx = pos[0] - row[0], dy = pos[1] - row[1], dz = pos[2] - row[2], d, j[3], e;
        double w = 1.0;
        if (checked_sqrt(dx * dx + dy * dy + dz * dz, &d) < 0)
            return -1;
        d = 1e-9 > d ? 1e-9 : d; /* max(..., 1e-9) */
        if (divide(dx, d, &j[0]) < 0 || divide(dy, d, &j[1]) < 0 || divide(dz, d, &j[2]) < 0)
            return -1;
        e = row[3] - d;
        if (pb->robust != INFINITY && weight(e, pb->robust, &w) < 0)
            return -1;
        for (int p = 0; p < 3; p++) {
            g[p] += w * j[p] * e;
            for (int q = 0; q < 3; q++)
                m[3 * p + q] += w * j[p] * j[q];
        }
    }
    int singular = inverse3(m, unit);
    if (singular != 0)
        return singular;
    for (int p = 0; p < 3; p++)
        step[p] = unit[3 * p] * g[0] + unit[3 * p + 1] * g[1] + unit[3 * p + 2] * g[2];
    return 0;
}

static PyObject *fix(const double *pos, int dims, const double *unit, long iteration,
                     double cost) {
    return Py_BuildValue("ddd(ddddddddd)ld", pos[0], pos[1], dims == 3 ? pos[2] : 0.0, unit[0],
                         unit[1], unit[2], unit[3], unit[4], unit[5], unit[6], unit[7], unit[8],
                         iteration, cost);
}

/* Gauss–Newton from pos, halving each step that would raise the cost: solve_2d_python's and
 * solve_3d_python's loop. */
static PyObject *solve(const Problem *pb, double *pos, long max_iterations, double converged,
                       double small, long max_halvings) {
    int dims = pb->dims;
    double now, next_cost = 0.0, next[3] = {pos[0], pos[1], pos[2]};
    if (cost(pb, pos, &now) < 0)
        return NULL;
    for (long iteration = 1; iteration <= max_iterations; iteration++) {
        double step[3] = {0.0, 0.0, 0.0}, unit[9], moved[3];
        int singular = dims == 2 ? step_2d(pb, pos, step, unit) : step_3d(pb, pos, step, unit);
        if (singular < 0)
            return NULL;
        if (singular)
            return PyUnicode_FromString("singular");
        double step2 = step[0] * step[0] + step[1] * step[1];
        if (dims == 3)
            step2 += step[2] * step[2];
        if (step2 < converged * converged) {
            for (int k = 0; k < dims; k++)
                moved[k] = pos[k] + step[k];
            return fix(moved, dims, unit, iteration, now);
        }
        long halving;
        for (halving = 0; halving < max_halvings; halving++) {
            for (int k = 0; k < dims; k++)
                next[k] = pos[k] + step[k];
            if (cost(pb, next, &next_cost) < 0)
                return NULL;
            if (next_cost <= now)
                break;
            for (int k = 0; k < dims; k++)
                step[k] *= 0.5;
        }
        if (halving == max_halvings) { /* no fraction of the step lowered the cost */
            if (step2 < small * small)
                return fix(pos, dims, unit, iteration, now);
            return PyUnicode_FromString("no_convergence");
        }
        for (int k = 0; k < dims; k++)
            pos[k] = next[k];
        now = next_cost;
    }
    return PyUnicode_FromString("no_convergence");
}

/* The rows as 4n doubles (PyMem_Free them); NULL with an exception set. */
static double *read_rows(PyObject *rows, Py_ssize_t *count) {
    PyObject *seq = PySequence_Fast(rows, "rows must be a sequence");
    if (seq == NULL)
        return NULL;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
    double *out = PyMem_Malloc(sizeof(double) * 4 * (n > 0 ? n : 1));
    if (out == NULL) {
        Py_DECREF(seq);
        PyErr_NoMemory();
        return NULL;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *row = PySequence_Fast(PySequence_Fast_GET_ITEM(seq, i), "a row must be a sequence");
        if (row == NULL)
            goto fail;
        if (PySequence_Fast_GET_SIZE(row) != 4) {
            Py_DECREF(row);
            PyErr_SetString(PyExc_ValueError, "a row holds 4 numbers: ax, ay, dz2, r");
            goto fail;
        }
        for (Py_ssize_t k = 0; k < 4; k++) {
            out[4 * i + k] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(row, k));
            if (out[4 * i + k] == -1.0 && PyErr_Occurred()) {
                Py_DECREF(row);
                goto fail;
            }
        }
        Py_DECREF(row);
    }
    Py_DECREF(seq);
    *count = n;
    return out;
fail:
    Py_DECREF(seq);
    PyMem_Free(out);
    return NULL;
}

/* Both entry points' end: the rows read, the solve, the rows freed. */
static PyObject *solve_rows(PyObject *rows_obj, Problem *pb, double *pos, long max_iterations,
                            double converged, double small, long max_halvings) {
    if (max_halvings < 1) {
        PyErr_SetString(PyExc_ValueError, "max_halvings must be at least 1");
        return NULL;
    }
    double *rows = read_rows(rows_obj, &pb->n);
    if (rows == NULL)
        return NULL;
    pb->rows = rows;
    PyObject *result = solve(pb, pos, max_iterations, converged, small, max_halvings);
    PyMem_Free(rows);
    return result;
}

static PyObject *solve_2d(PyObject *self, PyObject *args) {
    PyObject *rows;
    double pos[3] = {0.0, 0.0, 0.0}, converged, small;
    long max_iterations, max_halvings;
    Problem pb = {NULL, 0, 0.0, 2, 0, 0.0, 0.0};
    if (!PyArg_ParseTuple(args, "Oddldddl", &rows, &pos[0], &pos[1], &max_iterations,
                          &pb.robust, &converged, &small, &max_halvings))
        return NULL;
    return solve_rows(rows, &pb, pos, max_iterations, converged, small, max_halvings);
}

static PyObject *solve_3d(PyObject *self, PyObject *args) {
    PyObject *rows;
    double pos[3], converged, small;
    long max_iterations, max_halvings;
    Problem pb = {NULL, 0, 0.0, 3, 0, 0.0, 0.0};
    if (!PyArg_ParseTuple(args, "Odddldpddddl", &rows, &pos[0], &pos[1], &pos[2],
                          &max_iterations, &pb.robust, &pb.has_prior, &pb.height, &pb.weight_z,
                          &converged, &small, &max_halvings))
        return NULL;
    return solve_rows(rows, &pb, pos, max_iterations, converged, small, max_halvings);
}

static PyMethodDef methods[] = {
    {"solve_2d", solve_2d, METH_VARARGS, "multilateration.py's solve_2d_python, compiled."},
    {"solve_3d", solve_3d, METH_VARARGS, "multilateration.py's solve_3d_python, compiled."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_multilateration",
    "multilateration.py's range solvers, compiled (the same results to the bit).", -1, methods,
};

PyMODINIT_FUNC PyInit__multilateration(void) { return PyModule_Create(&module); }
