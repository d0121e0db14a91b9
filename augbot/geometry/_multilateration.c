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
 * solve_2d(rows, x, y, max_iterations, robust, converged_step, small_step, max_halvings):
 * rows a sequence of (ax, ay, dz2, r) sequences; returns (x, y, unit, iterations, cost), unit
 * the 9-tuple of the fix's covariance per unit range variance, or the NoFix reason.
 * solve_3d(rows, x, y, z, max_iterations, robust, has_prior, height, weight, converged_step,
 * small_step, max_halvings): rows of (ax, ay, az, r); returns (x, y, z, unit, iterations, cost)
 * or the NoFix reason.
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

/* _cost_2d: the sum of squared (or Huber) residuals at (x, y). */
static int cost_2d(const double *rows, Py_ssize_t n, double x, double y, double c, double *out) {
    double total = 0.0;
    for (Py_ssize_t i = 0; i < n; i++) {
        const double *row = rows + 4 * i;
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

static PyObject *fix(double x, double y, const double *unit, long iteration, double cost) {
    return Py_BuildValue("dd(ddddddddd)ld", x, y, unit[0], unit[1], unit[2], unit[3], unit[4],
                         unit[5], unit[6], unit[7], unit[8], iteration, cost);
}

static PyObject *solve(const double *rows, Py_ssize_t n, double x, double y, long max_iterations,
                       double robust, double converged, double small, long max_halvings) {
    double cost, new_cost = 0.0, nx = x, ny = y;
    if (cost_2d(rows, n, x, y, robust, &cost) < 0)
        return NULL;
    for (long iteration = 1; iteration <= max_iterations; iteration++) {
        double a11 = 0.0, a12 = 0.0, a22 = 0.0, b1 = 0.0, b2 = 0.0;
        for (Py_ssize_t i = 0; i < n; i++) {
            const double *row = rows + 4 * i;
            double dx = x - row[0], dy = y - row[1], d, jx, jy, e, w;
            if (checked_sqrt(dx * dx + dy * dy + row[2], &d) < 0)
                return NULL;
            d = 1e-9 > d ? 1e-9 : d; /* max(d, 1e-9): d itself unless 1e-9 is greater */
            if (divide(dx, d, &jx) < 0 || divide(dy, d, &jy) < 0)
                return NULL;
            e = row[3] - d;
            if (robust != INFINITY) {
                if (weight(e, robust, &w) < 0)
                    return NULL;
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
        double det = a11 * a22 - a12 * a12, spread, sx, sy, unit[9];
        if (squared(a11 + a22, &spread) < 0)
            return NULL;
        if (det <= 1e-9 * spread)
            return PyUnicode_FromString("singular");
        if (divide(a22 * b1 - a12 * b2, det, &sx) < 0 || divide(a11 * b2 - a12 * b1, det, &sy) < 0)
            return NULL;
        double step2 = sx * sx + sy * sy;
        if (divide(a22, det, &unit[0]) < 0 || divide(-a12, det, &unit[1]) < 0 ||
            divide(-a12, det, &unit[3]) < 0 || divide(a11, det, &unit[4]) < 0)
            return NULL;
        unit[2] = unit[5] = unit[6] = unit[7] = unit[8] = 0.0;
        if (step2 < converged * converged)
            return fix(x + sx, y + sy, unit, iteration, cost);
        long halving;
        for (halving = 0; halving < max_halvings; halving++) {
            nx = x + sx;
            ny = y + sy;
            if (cost_2d(rows, n, nx, ny, robust, &new_cost) < 0)
                return NULL;
            if (new_cost <= cost)
                break;
            sx *= 0.5;
            sy *= 0.5;
        }
        if (halving == max_halvings) { /* no fraction of the step lowered the cost */
            if (step2 < small * small)
                return fix(x, y, unit, iteration, cost);
            return PyUnicode_FromString("no_convergence");
        }
        x = nx;
        y = ny;
        cost = new_cost;
    }
    return PyUnicode_FromString("no_convergence");
}

static PyObject *solve_2d(PyObject *self, PyObject *args) {
    PyObject *rows_obj;
    double x, y, robust, converged, small;
    long max_iterations, max_halvings;
    if (!PyArg_ParseTuple(args, "Oddldddl", &rows_obj, &x, &y, &max_iterations, &robust,
                          &converged, &small, &max_halvings))
        return NULL;
    if (max_halvings < 1) {
        PyErr_SetString(PyExc_ValueError, "max_halvings must be at least 1");
        return NULL;
    }
    Py_ssize_t n;
    double *rows = read_rows(rows_obj, &n);
    if (rows == NULL)
        return NULL;
    PyObject *result = solve(rows, n, x, y, max_iterations, robust, converged, small, max_halvings);
    PyMem_Free(rows);
    return result;
}

/* _cost_3d: the sum of squared (or Huber) residuals at (x, y, z), the z prior's term added. */
static int cost_3d(const double *rows, Py_ssize_t n, double x, double y, double z, double c,
                   int has_prior, double height, double weight_z, double *out) {
    double total = 0.0;
    for (Py_ssize_t i = 0; i < n; i++) {
        const double *row = rows + 4 * i;
        double sx, sy, sz, d, e;
        if (squared(x - row[0], &sx) < 0 || squared(y - row[1], &sy) < 0 ||
            squared(z - row[2], &sz) < 0 || checked_sqrt(sx + sy + sz, &d) < 0)
            return -1;
        e = row[3] - d;
        total += c == INFINITY ? e * e : loss(e, c);
    }
    if (has_prior) {
        double sq;
        if (squared(height - z, &sq) < 0)
            return -1;
        total += weight_z * sq;
    }
    *out = total;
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

static PyObject *fix3(double x, double y, double z, const double *unit, long iteration,
                      double cost) {
    return Py_BuildValue("ddd(ddddddddd)ld", x, y, z, unit[0], unit[1], unit[2], unit[3], unit[4],
                         unit[5], unit[6], unit[7], unit[8], iteration, cost);
}

static PyObject *solve3(const double *rows, Py_ssize_t n, double x, double y, double z,
                        long max_iterations, double robust, int has_prior, double height,
                        double weight_z, double converged, double small, long max_halvings) {
    double cost, new_cost = 0.0, nx = x, ny = y, nz = z;
    if (cost_3d(rows, n, x, y, z, robust, has_prior, height, weight_z, &cost) < 0)
        return NULL;
    for (long iteration = 1; iteration <= max_iterations; iteration++) {
        double m[9] = {0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0}, g[3] = {0.0, 0.0, 0.0};
        if (has_prior) {
            m[8] = weight_z;
            g[2] = weight_z * (height - z);
        }
        for (Py_ssize_t i = 0; i < n; i++) {
            const double *row = rows + 4 * i;
            double dx = x - row[0], dy = y - row[1], dz = z - row[2], d, j[3], e, w = 1.0;
            if (checked_sqrt(dx * dx + dy * dy + dz * dz, &d) < 0)
                return NULL;
            d = 1e-9 > d ? 1e-9 : d; /* max(..., 1e-9) */
            if (divide(dx, d, &j[0]) < 0 || divide(dy, d, &j[1]) < 0 || divide(dz, d, &j[2]) < 0)
                return NULL;
            e = row[3] - d;
            if (robust != INFINITY && weight(e, robust, &w) < 0)
                return NULL;
            for (int p = 0; p < 3; p++) {
                g[p] += w * j[p] * e;
                for (int q = 0; q < 3; q++)
                    m[3 * p + q] += w * j[p] * j[q];
            }
        }
        double unit[9];
        int singular = inverse3(m, unit);
        if (singular < 0)
            return NULL;
        if (singular)
            return PyUnicode_FromString("singular");
        double sx = unit[0] * g[0] + unit[1] * g[1] + unit[2] * g[2];
        double sy = unit[3] * g[0] + unit[4] * g[1] + unit[5] * g[2];
        double sz = unit[6] * g[0] + unit[7] * g[1] + unit[8] * g[2];
        double step2 = sx * sx + sy * sy + sz * sz;
        if (step2 < converged * converged)
            return fix3(x + sx, y + sy, z + sz, unit, iteration, cost);
        long halving;
        for (halving = 0; halving < max_halvings; halving++) {
            nx = x + sx;
            ny = y + sy;
            nz = z + sz;
            if (cost_3d(rows, n, nx, ny, nz, robust, has_prior, height, weight_z, &new_cost) < 0)
                return NULL;
            if (new_cost <= cost)
                break;
            sx = sx * 0.5;
            sy = sy * 0.5;
            sz = sz * 0.5;
        }
        if (halving == max_halvings) {
            if (step2 < small * small)
                return fix3(x, y, z, unit, iteration, cost);
            return PyUnicode_FromString("no_convergence");
        }
        x = nx;
        y = ny;
        z = nz;
        cost = new_cost;
    }
    return PyUnicode_FromString("no_convergence");
}

static PyObject *solve_3d(PyObject *self, PyObject *args) {
    PyObject *rows_obj;
    double x, y, z, robust, height, weight_z, converged, small;
    long max_iterations, max_halvings;
    int has_prior;
    if (!PyArg_ParseTuple(args, "Odddldpddddl", &rows_obj, &x, &y, &z, &max_iterations, &robust,
                          &has_prior, &height, &weight_z, &converged, &small, &max_halvings))
        return NULL;
    if (max_halvings < 1) {
        PyErr_SetString(PyExc_ValueError, "max_halvings must be at least 1");
        return NULL;
    }
    Py_ssize_t n;
    double *rows = read_rows(rows_obj, &n);
    if (rows == NULL)
        return NULL;
    PyObject *result = solve3(rows, n, x, y, z, max_iterations, robust, has_prior, height,
                              weight_z, converged, small, max_halvings);
    PyMem_Free(rows);
    return result;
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
