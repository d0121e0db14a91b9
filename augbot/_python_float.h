/* Python's float arithmetic where it raises, for augbot's compiled parts (the EKF's hot path,
 * augbot/estimators/kalman/_kernel.c, and the range solvers, augbot/geometry/_multilateration.c):
 * each returns 0 with the result in *out, or -1 with the exception Python raises there set, in
 * its words. Built with -ffp-contract=off -fno-builtin, so pow and sqrt are libm's own, as
 * Python calls them. */
#ifndef AUGBOT_PYTHON_FLOAT_H
#define AUGBOT_PYTHON_FLOAT_H

#include <Python.h>
#include <math.h>

/* num / den; ZeroDivisionError for a zero den. */
static inline int divide(double num, double den, double *out) {
    if (den == 0.0) {
        PyErr_SetString(PyExc_ZeroDivisionError, "float division by zero");
        return -1;
    }
    *out = num / den;
    return 0;
}

/* math.sqrt(x); ValueError for a negative x. */
static inline int checked_sqrt(double x, double *out) {
    if (x < 0.0) {
        PyErr_SetString(PyExc_ValueError, "math domain error");
        return -1;
    }
    *out = sqrt(x);
    return 0;
}

/* x ** y as Python's float ** computes it: libm's pow, OverflowError where it overflows. */
static inline int checked_pow(double x, double y, double *out) {
    *out = pow(x, y);
    if (isinf(*out) && isfinite(x)) {
        PyErr_SetString(PyExc_OverflowError, "(34, 'Numerical result out of range')");
        return -1;
    }
    return 0;
}

#endif
