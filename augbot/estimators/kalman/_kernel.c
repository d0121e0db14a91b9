/* The EKF's hot path, compiled: the range loop (augbot.estimators.kalman.range.apply_ranges),
 * the two motion models' predictions (holonomic.py's and differential_drive.py's _predict), the
 * differential-drive model's whole IMU sample (its prediction, trace and compass update), and
 * the rigid body's rows of ranges (update.py's spreads and update_rows).
 *
 * The same operations in the same order as the Python code (apply_ranges_python, and each
 * model's _predict_python),
 * so the same result to the last bit: IEEE doubles, each product and sum rounded on its own
 * (built with -ffp-contract=off: no fused multiply-add, which aarch64 would otherwise use;
 * -fno-builtin: pow(x, 2.0) is libm's pow, as in Python, not x * x), and the same libm sqrt, log,
 * exp, pow, sin, cos and remainder. Where Python's float arithmetic raises (a division by zero,
 * the square root of a negative number, exp or ** overflowing, cos, sin or remainder of an
 * infinite angle), this raises the same exception.
 *
 * It takes the state and covariance as lists, works on C arrays, and returns new lists: the
 * filter's state and covariance are replaced, never changed in place, as in Python.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "_python_float.h"

#define MAX_STATES 16

/* range.py's constants, set once by configure() so that they are written in one place. */
static double too_close_m, log_2pi, outlier_density, alpha, clip_times, floor_var, ceiling_var;

static PyObject *configure(PyObject *self, PyObject *args) {
    if (!PyArg_ParseTuple(args, "ddddddd", &too_close_m, &log_2pi, &outlier_density, &alpha,
                          &clip_times, &floor_var, &ceiling_var))
        return NULL;
    Py_RETURN_NONE;
}

/* The scalar Kalman update (update.py's scalar_update): K = P Hᵀ / variance, x + K ν,
 * P − K (P Hᵀ)ᵀ, in place on the C arrays; -1 (ZeroDivisionError) for a zero variance. */
static int update(double *s, double p[][MAX_STATES], const double *ph, Py_ssize_t n,
                  double variance, double innovation) {
    double gain[MAX_STATES];
    for (Py_ssize_t i = 0; i < n; i++)
        if (divide(ph[i], variance, &gain[i]) < 0)
            return -1;
    for (Py_ssize_t i = 0; i < n; i++) {
        s[i] = s[i] + gain[i] * innovation;
        for (Py_ssize_t j = 0; j < n; j++)
            p[i][j] = p[i][j] - gain[i] * ph[j];
    }
    return 0;
}

/* Python's math.cos, math.sin and math.remainder refuse an infinite argument. */
static int finite_angle(double x) {
    if (isinf(x)) {
        PyErr_SetString(PyExc_ValueError, "math domain error");
        return -1;
    }
    return 0;
}

static int read_vector(PyObject *list, double *out, Py_ssize_t n) {
    for (Py_ssize_t i = 0; i < n; i++) {
        out[i] = PyFloat_AsDouble(PyList_GET_ITEM(list, i));
        if (out[i] == -1.0 && PyErr_Occurred())
            return -1;
    }
    return 0;
}

static PyObject *float_list(const double *values, Py_ssize_t n) {
    PyObject *list = PyList_New(n);
    if (list == NULL)
        return NULL;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *v = PyFloat_FromDouble(values[i]);
        if (v == NULL) {
            Py_DECREF(list);
            return NULL;
        }
        PyList_SET_ITEM(list, i, v);
    }
    return list;
}

static int read_matrix(PyObject *cov_in, double p[MAX_STATES][MAX_STATES], Py_ssize_t n) {
    if (!PyList_Check(cov_in) || PyList_GET_SIZE(cov_in) != n) {
        PyErr_SetString(PyExc_ValueError, "the covariance is not n by n");
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *row = PyList_GET_ITEM(cov_in, i);
        if (!PyList_Check(row) || PyList_GET_SIZE(row) != n) {
            PyErr_SetString(PyExc_ValueError, "the covariance is not n by n");
            return -1;
        }
        if (read_vector(row, p[i], n) < 0)
            return -1;
    }
    return 0;
}

static PyObject *matrix_list(double p[MAX_STATES][MAX_STATES], Py_ssize_t n) {
    PyObject *out = PyList_New(n);
    if (out == NULL)
        return NULL;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *row = float_list(p[i], n);
        if (row == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        PyList_SET_ITEM(out, i, row);
    }
    return out;
}

/* (state, cov) as new lists. */
static PyObject *state_and_cov(const double *s, double p[MAX_STATES][MAX_STATES], Py_ssize_t n) {
    PyObject *state_out = float_list(s, n);
    if (state_out == NULL)
        return NULL;
    PyObject *cov_out = matrix_list(p, n);
    if (cov_out == NULL) {
        Py_DECREF(state_out);
        return NULL;
    }
    return Py_BuildValue("(NN)", state_out, cov_out);
}

/* The state back into its list, in place (as the Python prediction changes it). */
static int write_vector(PyObject *list, const double *values, Py_ssize_t n) {
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *v = PyFloat_FromDouble(values[i]);
        if (v == NULL || PyList_SetItem(list, i, v) < 0)
            return -1;
    }
    return 0;
}

static int read_state(PyObject *state, double *s, Py_ssize_t *n) {
    *n = PyList_GET_SIZE(state);
    if (*n < 1 || *n > MAX_STATES) {
        PyErr_SetString(PyExc_ValueError, "too many states for the compiled kernel");
        return -1;
    }
    return read_vector(state, s, *n);
}

/* apply_ranges(state, cov, ranges, noise, gate2, huber_k, scoring, loglik, height, z_index,
 *              offset_index, learning, learnt_var, learnt_least)
 *   -> (state, cov, applied, loglik, scored, gated, downweighted, learnt_var, gated_first)
 * z_index, offset_index: -1 for none; learning: whether learnt_var is the noise, and taught;
 * gated_first: whether a range was gated before any was down-weighted (the order in which the
 * Python loop first counts them, which a Counter keeps). */
static PyObject *apply_ranges(PyObject *self, PyObject *args) {
    PyObject *state_in, *cov_in, *ranges;
    double noise, gate2, k, loglik, height, learnt_var, least;
    int scoring, learning;
    Py_ssize_t z, o;
    if (!PyArg_ParseTuple(args, "O!OO!dddpddnnpdd", &PyList_Type, &state_in, &cov_in,
                          &PyList_Type, &ranges, &noise, &gate2, &k, &scoring, &loglik,
                          &height, &z, &o, &learning, &learnt_var, &least))
        return NULL;
    Py_ssize_t n;
    double s[MAX_STATES], p[MAX_STATES][MAX_STATES], ph[MAX_STATES];
    if (read_state(state_in, s, &n) < 0 || read_matrix(cov_in, p, n) < 0)
        return NULL;
    if (n < 2 || z >= n || o >= n) {
        PyErr_SetString(PyExc_ValueError, "apply_ranges: z or the offset outside the state");
        return NULL;
    }
    double k2 = k * k;
    long scored = 0, gated = 0, downweighted = 0;
    int gated_first = 0;
    Py_ssize_t count = PyList_GET_SIZE(ranges);
    PyObject *applied = PyList_New(count);
    if (applied == NULL)
        return NULL;
    for (Py_ssize_t r = 0; r < count; r++) {
        PyObject *item = PyList_GET_ITEM(ranges, r);
        double ax, ay, az, measured;
        if (!PyArg_ParseTuple(item, "dddd", &ax, &ay, &az, &measured))
            goto fail;
        double dx = s[0] - ax, dy = s[1] - ay;
        double dz = (z < 0 ? height : s[z]) - az;
        double predicted = sqrt(dx * dx + dy * dy + dz * dz);
        if (predicted < too_close_m) {
            PyList_SET_ITEM(applied, r, Py_NewRef(Py_True));
            continue;
        }
        double h0 = dx / predicted, h1 = dy / predicted, h2 = dz / predicted;
        double spread;
        for (Py_ssize_t i = 0; i < n; i++) /* P Hᵀ (range.py's _ph) */
            ph[i] = z < 0 ? p[i][0] * h0 + p[i][1] * h1 : p[i][0] * h0 + p[i][1] * h1 + p[i][z] * h2;
        spread = h0 * ph[0] + h1 * ph[1];
        if (z >= 0)
            spread = spread + h2 * ph[z];
        if (o >= 0) { /* _with_offset: H gains a 1 at the offset */
            spread = spread + (2 * ph[o] + p[o][o]);
            for (Py_ssize_t i = 0; i < n; i++)
                ph[i] = ph[i] + p[i][o];
            predicted += s[o];
        }
        double innovation = measured - predicted;
        double var = noise;
        if (learning) { /* RangeNoise.observe */
            var = learnt_var;
            double quarter = var / 4;
            double clip = clip_times * (spread + (quarter > least ? quarter : least));
            double square = innovation * innovation;
            double taught = var + alpha * ((clip < square ? clip : square) - spread - var);
            if (taught < floor_var)
                taught = floor_var;
            else if (taught > ceiling_var)
                taught = ceiling_var;
            learnt_var = taught;
        }
        double variance = spread + var; /* RobustGate.noise */
        double z2;
        if (divide(innovation * innovation, variance, &z2) < 0)
            goto fail;
        if (scoring) {
            double exponent = -0.5 * (z2 + log_2pi), e = exp(exponent), root, ratio;
            if (isinf(e) && isfinite(exponent)) {
                PyErr_SetString(PyExc_OverflowError, "math range error");
                goto fail;
            }
            if (checked_sqrt(variance, &root) < 0 || divide(e, root, &ratio) < 0)
                goto fail;
            double density = ratio + outlier_density;
            if (density <= 0.0) {
                PyErr_SetString(PyExc_ValueError, "math domain error");
                goto fail;
            }
            loglik += log(density);
            scored += 1;
        }
        if (z2 > gate2) {
            if (gated == 0 && downweighted == 0)
                gated_first = 1;
            gated += 1;
            PyList_SET_ITEM(applied, r, Py_NewRef(Py_False));
            continue;
        }
        if (z2 > k2) {
            double root;
            downweighted += 1;
            if (checked_sqrt(z2, &root) < 0 || divide(var * root, k, &var) < 0)
                goto fail;
        }
        if (update(s, p, ph, n, spread + var, innovation) < 0)
            goto fail;
        PyList_SET_ITEM(applied, r, Py_NewRef(Py_True));
    }
    PyObject *state_out = float_list(s, n), *cov_out = matrix_list(p, n);
    if (state_out == NULL || cov_out == NULL) {
        Py_XDECREF(state_out);
        Py_XDECREF(cov_out);
        goto fail;
    }
    return Py_BuildValue("(NNNdllldN)", state_out, cov_out, applied, loglik, scored, gated,
                         downweighted, learnt_var, PyBool_FromLong(gated_first));
fail:
    /* the items not yet set are NULL, which list deallocation skips */
    Py_DECREF(applied);
    return NULL;
}


/* predict_holonomic(state, cov, dt, pairs, q, offset_index, offset_q) -> cov
 * holonomic.py's prediction: constant velocity on each (position, velocity) pair of ``pairs``,
 * white acceleration of density q, the offset (offset_index, -1: none) drifting by offset_q per
 * second. The state is changed in place; the covariance is a new one. */
static PyObject *predict_holonomic(PyObject *self, PyObject *args) {
    PyObject *state, *cov_in, *pairs;
    double dt, q, offset_q;
    Py_ssize_t o, n;
    if (!PyArg_ParseTuple(args, "O!OdO!dnd", &PyList_Type, &state, &cov_in, &dt, &PyTuple_Type,
                          &pairs, &q, &o, &offset_q))
        return NULL;
    double s[MAX_STATES], p[MAX_STATES][MAX_STATES];
    if (read_state(state, s, &n) < 0 || read_matrix(cov_in, p, n) < 0)
        return NULL;
    Py_ssize_t count = PyTuple_GET_SIZE(pairs), pos[3], vel[3];
    if (count > 3 || o >= n) {
        PyErr_SetString(PyExc_ValueError, "predict_holonomic: bad pairs or offset");
        return NULL;
    }
    for (Py_ssize_t k = 0; k < count; k++) {
        if (!PyArg_ParseTuple(PyTuple_GET_ITEM(pairs, k), "nn", &pos[k], &vel[k]))
            return NULL;
        if (pos[k] < 0 || pos[k] >= n || vel[k] < 0 || vel[k] >= n) {
            PyErr_SetString(PyExc_ValueError, "predict_holonomic: a pair outside the state");
            return NULL;
        }
    }
    for (Py_ssize_t k = 0; k < count; k++) {
        Py_ssize_t a = pos[k], v = vel[k];
        s[a] += s[v] * dt;
        for (Py_ssize_t j = 0; j < n; j++)
            p[a][j] += dt * p[v][j];
        for (Py_ssize_t i = 0; i < n; i++)
            p[i][a] += dt * p[i][v];
    }
    double cube, square;
    if (checked_pow(dt, 3.0, &cube) < 0 || checked_pow(dt, 2.0, &square) < 0)
        return NULL;
    double q3 = q * cube / 3, q2 = q * square / 2, q1 = q * dt;
    for (Py_ssize_t k = 0; k < count; k++) {
        Py_ssize_t a = pos[k], v = vel[k];
        p[a][a] += q3;
        p[a][v] += q2;
        p[v][a] += q2;
        p[v][v] += q1;
    }
    if (o >= 0)
        p[o][o] += offset_q * dt;
    if (write_vector(state, s, n) < 0)
        return NULL;
    return matrix_list(p, n);
}

static double wrap_angle(double angle) { /* augbot.geometry.angles.wrap_angle */
    double wrapped = remainder(angle, 2 * M_PI);
    return wrapped == -M_PI ? M_PI : wrapped;
}

/* differential_drive.py's _predict_python on C arrays: the state s predicted in place, the
 * new covariance in r; -1, with Python's exception (the cosine of an infinite heading, dt ** 3
 * overflowing) and nothing changed, where the Python raises. */
static int drive_predict(double *s, double p[][MAX_STATES], double r[][MAX_STATES], Py_ssize_t n,
                         double dt, int use_accel, double accel, double qa, double qt,
                         Py_ssize_t o, double offset_q, Py_ssize_t b, double bias_q) {
    double heading = s[2], speed = s[3], cube, square;
    if (finite_angle(heading) < 0 || finite_angle(heading + s[4] * dt) < 0 ||
        checked_pow(dt, 3.0, &cube) < 0 || checked_pow(dt, 2.0, &square) < 0)
        return -1;
    double c = cos(heading), si = sin(heading);
    s[0] += speed * c * dt;
    s[1] += speed * si * dt;
    s[2] = wrap_angle(heading + s[4] * dt);
    if (use_accel)
        s[3] = speed + accel * dt;
    double g02 = -speed * si * dt, g03 = c * dt, g12 = speed * c * dt, g13 = si * dt;
    /* F P: rows 0-2 */
    double a[3][MAX_STATES];
    for (Py_ssize_t j = 0; j < n; j++) {
        a[0][j] = p[0][j] + g02 * p[2][j] + g03 * p[3][j];
        a[1][j] = p[1][j] + g12 * p[2][j] + g13 * p[3][j];
        a[2][j] = p[2][j] + dt * p[4][j];
    }
    /* (F P) Fᵀ: columns 0-2 of every row */
    for (Py_ssize_t i = 0; i < n; i++) {
        const double *x = i < 3 ? a[i] : p[i];
        r[i][0] = x[0] + g02 * x[2] + g03 * x[3];
        r[i][1] = x[1] + g12 * x[2] + g13 * x[3];
        r[i][2] = x[2] + dt * x[4];
        for (Py_ssize_t j = 3; j < n; j++)
            r[i][j] = x[j];
    }
    r[0][0] += qa * cube / 3;
    r[1][1] += qa * cube / 3;
    r[3][3] += qa * dt;
    r[2][2] += qt * cube / 3;
    r[2][4] += qt * square / 2;
    r[4][2] += qt * square / 2;
    r[4][4] += qt * dt;
    if (o >= 0)
        r[o][o] += offset_q * dt;
    if (b >= 0)
        r[b][b] += bias_q * dt;
    return 0;
}

/* differential_drive.py's _jacobian into f (zeros): at heading (cos c, sin s) and speed, for a
 * state of n, the offsets after the fifth carried as they are. */
static void drive_transition(double f[][MAX_STATES], double c, double s, double speed, double dt,
                             Py_ssize_t n) {
    for (Py_ssize_t i = 0; i < n; i++)
        f[i][i] = 1.0;
    f[0][2] = -speed * s * dt;
    f[0][3] = c * dt;
    f[1][2] = speed * c * dt;
    f[1][3] = s * dt;
    f[2][4] = dt;
}

/* predict_drive(state, cov, dt, use_accel, accel, qa, qt, offset_index, offset_q, bias_index,
 *               bias_q) -> cov
 * differential_drive.py's prediction of (x, y, heading, speed, turn rate[, the ranges' offset]
 * [, the compass's offset]): the unicycle, the speed taking the IMU's acceleration when
 * use_accel, white acceleration (qa) and angular acceleration (qt), the offsets drifting. The
 * state is changed in place; the covariance is a new one. */
static PyObject *predict_drive(PyObject *self, PyObject *args) {
    PyObject *state, *cov_in;
    double dt, accel, qa, qt, offset_q, bias_q;
    int use_accel;
    Py_ssize_t o, b, n;
    if (!PyArg_ParseTuple(args, "O!Odpdddndnd", &PyList_Type, &state, &cov_in, &dt, &use_accel,
                          &accel, &qa, &qt, &o, &offset_q, &b, &bias_q))
        return NULL;
    double s[MAX_STATES], p[MAX_STATES][MAX_STATES], r[MAX_STATES][MAX_STATES];
    if (read_state(state, s, &n) < 0 || read_matrix(cov_in, p, n) < 0)
        return NULL;
    if (n < 5 || o >= n || b >= n) {
        PyErr_SetString(PyExc_ValueError, "predict_drive: not a differential-drive filter");
        return NULL;
    }
    if (drive_predict(s, p, r, n, dt, use_accel, accel, qa, qt, o, offset_q, b, bias_q) < 0)
        return NULL;
    if (write_vector(state, s, n) < 0)
        return NULL;
    return matrix_list(r, n);
}

/* The doubles of a vector, and of an n-by-n matrix row by row, as bytes (filter_bank.packed and
 * packed_matrix). */
static PyObject *packed_vector(const double *v, Py_ssize_t n) {
    return PyBytes_FromStringAndSize((const char *)v, n * (Py_ssize_t)sizeof(double));
}

static PyObject *packed_matrix(double m[][MAX_STATES], Py_ssize_t n) {
    PyObject *out = PyBytes_FromStringAndSize(NULL, n * n * (Py_ssize_t)sizeof(double));
    if (out == NULL)
        return NULL;
    double *v = (double *)PyBytes_AS_STRING(out);
    for (Py_ssize_t i = 0; i < n; i++)
        memcpy(v + i * n, m[i], n * sizeof(double));
    return out;
}

/* drive_imu(state, cov, dt, use_accel, accel, qa, qt, offset_index, offset_q, bias_index,
 *           bias_q, traced, fuse, yaw, heading_var, bias_max) -> (state, cov, packs) or None
 * differential_drive.py's IMU sample once its times are checked, in one call: the prediction
 * by dt (none for a dt of 0.0), then with fuse the compass's yaw (heading.py's heading_update,
 * the compass's offset held within bias_max after it). As in the Python, the state list takes
 * the predicted values in place, the update's are a new list, the covariance is a new one.
 * packs, for a traced filter that was predicted: the step closed and the one opened, as
 * filter_bank.trace_predict and trace_predicted pack them: (closed state, closed covariance,
 * transition, predicted state, predicted covariance); None otherwise. None in place of it all,
 * with nothing changed, where the Python raises (an infinite heading or innovation, dt ** 3
 * overflowing, a zero variance): the caller then runs the Python, which raises there. */
static PyObject *drive_imu(PyObject *self, PyObject *args) {
    PyObject *state, *cov_in;
    double dt, accel, qa, qt, offset_q, bias_q, yaw, noise, bias_max;
    int use_accel, traced, fuse;
    Py_ssize_t o, b, n;
    if (!PyArg_ParseTuple(args, "O!Odpdddndndppddd", &PyList_Type, &state, &cov_in, &dt,
                          &use_accel, &accel, &qa, &qt, &o, &offset_q, &b, &bias_q, &traced,
                          &fuse, &yaw, &noise, &bias_max))
        return NULL;
    double s[MAX_STATES], p[MAX_STATES][MAX_STATES];
    if (read_state(state, s, &n) < 0 || read_matrix(cov_in, p, n) < 0)
        return NULL;
    if (n < 5 || o >= n || b >= n) {
        PyErr_SetString(PyExc_ValueError, "drive_imu: not a differential-drive filter");
        return NULL;
    }
    int predicted = dt != 0.0, packing = traced && predicted;
    double closed_s[MAX_STATES], closed_p[MAX_STATES][MAX_STATES];
    double f[MAX_STATES][MAX_STATES] = {{0.0}}, r[MAX_STATES][MAX_STATES];
    if (predicted) {
        double heading = s[2], speed = s[3];
        if (packing) {
            memcpy(closed_s, s, sizeof s);
            memcpy(closed_p, p, sizeof p);
        }
        if (drive_predict(s, p, r, n, dt, use_accel, accel, qa, qt, o, offset_q, b, bias_q) < 0) {
            PyErr_Clear();
            Py_RETURN_NONE;
        }
        memcpy(p, r, sizeof p);
        if (packing) /* the transition at the heading predicted from */
            drive_transition(f, cos(heading), sin(heading), speed, dt, n);
    }
    double us[MAX_STATES], up[MAX_STATES][MAX_STATES];
    if (fuse) { /* heading_update: H = e_heading (+ e_bias), on copies until nothing can raise */
        double ph[MAX_STATES];
        for (Py_ssize_t i = 0; i < n; i++)
            ph[i] = b >= 0 ? p[i][2] + p[i][b] : p[i][2];
        double expected = b >= 0 ? s[2] + s[b] : s[2];
        double variance = b >= 0 ? ph[2] + ph[b] + noise : ph[2] + noise;
        double innovation = yaw - expected;
        if (isinf(innovation) || variance == 0.0)
            Py_RETURN_NONE;
        memcpy(us, s, sizeof s);
        memcpy(up, p, sizeof p);
        if (update(us, up, ph, n, variance, wrap_angle(innovation)) < 0)
            return NULL; /* not reached: the variance is not zero */
        if (isinf(us[2]))
            Py_RETURN_NONE;
        us[2] = wrap_angle(us[2]);
        if (b >= 0 && fabs(us[b]) > bias_max)
            us[b] = copysign(bias_max, us[b]);
    }
    PyObject *packs = Py_None;
    Py_INCREF(Py_None);
    if (packing) {
        Py_DECREF(Py_None);
        packs = Py_BuildValue("(NNNNN)", packed_vector(closed_s, n), packed_matrix(closed_p, n),
                              packed_matrix(f, n), packed_vector(s, n), packed_matrix(p, n));
        if (packs == NULL)
            return NULL;
    }
    if (predicted && write_vector(state, s, n) < 0) {
        Py_DECREF(packs);
        return NULL;
    }
    PyObject *state_out, *cov_out;
    if (fuse) {
        state_out = float_list(us, n);
        cov_out = matrix_list(up, n);
    } else {
        Py_INCREF(state);
        state_out = state;
        if (predicted) {
            cov_out = matrix_list(p, n);
        } else {
            Py_INCREF(cov_in);
            cov_out = cov_in;
        }
    }
    if (state_out == NULL || cov_out == NULL) {
        Py_XDECREF(state_out);
        Py_XDECREF(cov_out);
        Py_DECREF(packs);
        return NULL;
    }
    return Py_BuildValue("(NNN)", state_out, cov_out, packs);
}

/* scalar_update(state, cov, ph, variance, innovation) -> (state, cov)
 * update.py's scalar_update: K = P Hᵀ / variance, x + K ν, P − K (P Hᵀ)ᵀ, as new lists. */
static PyObject *scalar_update(PyObject *self, PyObject *args) {
    PyObject *state_in, *cov_in, *ph_in;
    double variance, innovation;
    Py_ssize_t n;
    if (!PyArg_ParseTuple(args, "O!OO!dd", &PyList_Type, &state_in, &cov_in, &PyList_Type, &ph_in,
                          &variance, &innovation))
        return NULL;
    double s[MAX_STATES], p[MAX_STATES][MAX_STATES], ph[MAX_STATES];
    if (read_state(state_in, s, &n) < 0 || read_matrix(cov_in, p, n) < 0)
        return NULL;
    if (PyList_GET_SIZE(ph_in) != n) {
        PyErr_SetString(PyExc_ValueError, "scalar_update: P Hᵀ is not the state's length");
        return NULL;
    }
    if (read_vector(ph_in, ph, n) < 0)
        return NULL;
    if (update(s, p, ph, n, variance, innovation) < 0)
        return NULL;
    return state_and_cov(s, p, n);
}

/* H P Hᵀ of row h, with P Hᵀ left in ph: each sum added from 0.0 in order over the row's
 * entries other than zero (update.py's _spread; their places in nz, *count of them). */
static double spread_of(double p[][MAX_STATES], const double *h, double *ph, Py_ssize_t n,
                        Py_ssize_t *nz, Py_ssize_t *count) {
    *count = 0;
    for (Py_ssize_t j = 0; j < n; j++)
        if (h[j] != 0.0)
            nz[(*count)++] = j;
    for (Py_ssize_t i = 0; i < n; i++) {
        double total = 0.0;
        for (Py_ssize_t k = 0; k < *count; k++)
            total += p[i][nz[k]] * h[nz[k]];
        ph[i] = total;
    }
    double spread = 0.0;
    for (Py_ssize_t k = 0; k < *count; k++)
        spread += h[nz[k]] * ph[nz[k]];
    return spread;
}

static int read_row(PyObject *row, double *h, Py_ssize_t n) {
    if (!PyList_Check(row) || PyList_GET_SIZE(row) != n) {
        PyErr_SetString(PyExc_ValueError, "a row is not the state's length");
        return -1;
    }
    return read_vector(row, h, n);
}

/* spreads(cov, rows) -> [H P Hᵀ of each row]: update.py's spreads_python. */
static PyObject *spreads(PyObject *self, PyObject *args) {
    PyObject *cov_in, *rows;
    if (!PyArg_ParseTuple(args, "O!O!", &PyList_Type, &cov_in, &PyList_Type, &rows))
        return NULL;
    Py_ssize_t n = PyList_GET_SIZE(cov_in);
    if (n < 1 || n > MAX_STATES) {
        PyErr_SetString(PyExc_ValueError, "too many states for the compiled kernel");
        return NULL;
    }
    double p[MAX_STATES][MAX_STATES], h[MAX_STATES], ph[MAX_STATES];
    Py_ssize_t nz[MAX_STATES], count;
    if (read_matrix(cov_in, p, n) < 0)
        return NULL;
    Py_ssize_t m = PyList_GET_SIZE(rows);
    PyObject *out = PyList_New(m);
    if (out == NULL)
        return NULL;
    for (Py_ssize_t k = 0; k < m; k++) {
        PyObject *v;
        if (read_row(PyList_GET_ITEM(rows, k), h, n) < 0 ||
            (v = PyFloat_FromDouble(spread_of(p, h, ph, n, nz, &count))) == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        PyList_SET_ITEM(out, k, v);
    }
    return out;
}

/* update_rows(state, cov, rows, innovations, variances) -> (state, cov)
 * update.py's update_rows_python: one scalar update per row, its P Hᵀ at the covariance the last
 * left and its innovation less H (x − x₀); each sum added from 0.0 in order, as new lists. */
static PyObject *update_rows(PyObject *self, PyObject *args) {
    PyObject *state_in, *cov_in, *rows, *innovations, *variances;
    Py_ssize_t n;
    if (!PyArg_ParseTuple(args, "O!OO!O!O!", &PyList_Type, &state_in, &cov_in, &PyList_Type,
                          &rows, &PyList_Type, &innovations, &PyList_Type, &variances))
        return NULL;
    double s0[MAX_STATES], s[MAX_STATES], p[MAX_STATES][MAX_STATES], h[MAX_STATES], ph[MAX_STATES];
    Py_ssize_t nz[MAX_STATES], count;
    if (read_state(state_in, s0, &n) < 0 || read_matrix(cov_in, p, n) < 0)
        return NULL;
    Py_ssize_t m = PyList_GET_SIZE(rows);
    if (PyList_GET_SIZE(innovations) != m || PyList_GET_SIZE(variances) != m) {
        PyErr_SetString(PyExc_ValueError, "update_rows: as many innovations and variances as rows");
        return NULL;
    }
    memcpy(s, s0, sizeof(double) * (size_t)n);
    for (Py_ssize_t k = 0; k < m; k++) {
        double innovation = PyFloat_AsDouble(PyList_GET_ITEM(innovations, k));
        if (innovation == -1.0 && PyErr_Occurred())
            return NULL;
        double noise = PyFloat_AsDouble(PyList_GET_ITEM(variances, k));
        if (noise == -1.0 && PyErr_Occurred())
            return NULL;
        if (read_row(PyList_GET_ITEM(rows, k), h, n) < 0)
            return NULL;
        double variance = spread_of(p, h, ph, n, nz, &count) + noise;
        double moved = 0.0;
        for (Py_ssize_t q = 0; q < count; q++)
            moved += h[nz[q]] * (s[nz[q]] - s0[nz[q]]);
        if (update(s, p, ph, n, variance, innovation - moved) < 0)
            return NULL;
    }
    return state_and_cov(s, p, n);
}

/* drive_jacobian(c, s, speed, dt, n) -> the differential-drive transition Jacobian, n by n
 * (differential_drive.py's _jacobian: the same products; floats where it has the ints 0 and 1,
 * which are the same values to the smoother that reads it). */
static PyObject *drive_jacobian(PyObject *self, PyObject *args) {
    double c, s, speed, dt;
    Py_ssize_t n;
    if (!PyArg_ParseTuple(args, "ddddn", &c, &s, &speed, &dt, &n))
        return NULL;
    if (n < 5 || n > MAX_STATES) {
        PyErr_SetString(PyExc_ValueError, "drive_jacobian: not a differential-drive filter");
        return NULL;
    }
    double f[MAX_STATES][MAX_STATES] = {{0.0}};
    drive_transition(f, c, s, speed, dt, n);
    return matrix_list(f, n);
}

/* pack(rows, width) -> bytes: the numbers of ``rows`` (a list of lists of ``width``: a
 * matrix's rows) as native doubles, in order, for numpy.frombuffer (filter_bank.packed_matrix:
 * the smoother's trace kept compact). */
static PyObject *pack(PyObject *self, PyObject *args) {
    PyObject *rows;
    Py_ssize_t width;
    if (!PyArg_ParseTuple(args, "O!n", &PyList_Type, &rows, &width))
        return NULL;
    Py_ssize_t count = PyList_GET_SIZE(rows);
    PyObject *out = PyBytes_FromStringAndSize(NULL, count * width * (Py_ssize_t)sizeof(double));
    if (out == NULL)
        return NULL;
    double *v = (double *)PyBytes_AS_STRING(out);
    for (Py_ssize_t k = 0; k < count; k++, v += width) {
        PyObject *row = PyList_GET_ITEM(rows, k);
        if (!PyList_Check(row) || PyList_GET_SIZE(row) != width) {
            Py_DECREF(out);
            PyErr_SetString(PyExc_ValueError, "pack: the rows are not all of the one width");
            return NULL;
        }
        if (read_vector(row, v, width) < 0) {
            Py_DECREF(out);
            return NULL;
        }
    }
    return out;
}

/* The smoother's backward pass (smoother.py's Smoother._backward_python), with the BLAS
 * routines numpy's matmul calls for those products, called with the arguments numpy passes
 * them (numpy/_core/src/umath/matmul.c.src: a C-ordered n-by-n matrix times a vector is
 * gemv(ColMajor, Trans, n, n, 1, A, n, x, 1, 0, y, 1); times a C-ordered matrix,
 * gemm(RowMajor, NoTrans, NoTrans, ...); times a C-ordered matrix's transpose, gemm(RowMajor,
 * NoTrans, Trans, ...)), so the same results to the bit; the subtractions, sums and angle
 * wraps are the same IEEE operations as numpy's and Python's. The addresses of the two routines
 * come from blas.py (set_blas), which checks the result against numpy's before it is used.
 * Every integer argument is passed as 64 bits: right for the 64-bit-integer BLAS numpy's wheels
 * carry, and for a 32-bit one too (x86-64 and aarch64 read the low half of the register or of
 * the 8-byte stack slot). */
typedef void (*gemv_fn)(int, int, int64_t, int64_t, double, const double *, int64_t,
                        const double *, int64_t, double, double *, int64_t);
typedef void (*gemm_fn)(int, int, int, int64_t, int64_t, int64_t, double, const double *,
                        int64_t, const double *, int64_t, double, double *, int64_t);
static gemv_fn blas_gemv = NULL;
static gemm_fn blas_gemm = NULL;
enum { ROW_MAJOR = 101, COL_MAJOR = 102, NO_TRANS = 111, TRANS = 112 };

static PyObject *set_blas(PyObject *self, PyObject *args) {
    unsigned long long gemv, gemm;
    if (!PyArg_ParseTuple(args, "KK", &gemv, &gemm))
        return NULL;
    blas_gemv = (gemv_fn)(uintptr_t)gemv;
    blas_gemm = (gemm_fn)(uintptr_t)gemm;
    Py_RETURN_NONE;
}

/* wrap_angle: math.remainder(a, tau), and pi for -pi (angles.py). */
static int wrap(double *a) {
    if (finite_angle(*a) < 0)
        return -1;
    double w = remainder(*a, 2.0 * M_PI);
    *a = w == -M_PI ? M_PI : w;
    return 0;
}

static int read_buffer(PyObject *obj, Py_buffer *view, Py_ssize_t doubles, const char *name) {
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return -1;
    if (view->format == NULL || strcmp(view->format, "d") != 0) {
        PyErr_Format(PyExc_TypeError, "smooth_backward: %s is not of doubles", name);
        PyBuffer_Release(view);
        return -1;
    }
    if (view->len != doubles * (Py_ssize_t)sizeof(double)) {
        PyErr_Format(PyExc_ValueError, "smooth_backward: %s holds %zd bytes, not %zd", name,
                     view->len, doubles * (Py_ssize_t)sizeof(double));
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* smooth_backward(gains, x, p, pred_x, pred_p, steps, n, angles) -> (states, covariances):
 * the smoothed state and covariance of each of ``steps`` steps, in step order, as native
 * doubles (numpy.frombuffer), from the filtered states ``x`` and covariances ``p`` of every
 * step, the gains C_k and the predictions of the steps after the first. */
static PyObject *smooth_backward(PyObject *self, PyObject *args) {
    PyObject *objects[5], *angles;
    Py_ssize_t steps, n;
    if (!PyArg_ParseTuple(args, "OOOOOnnO!", &objects[0], &objects[1], &objects[2],
                          &objects[3], &objects[4], &steps, &n, &PyTuple_Type, &angles))
        return NULL;
    if (blas_gemv == NULL || blas_gemm == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "smooth_backward: no BLAS set (set_blas)");
        return NULL;
    }
    if (n < 1 || n > MAX_STATES || steps < 1) {
        PyErr_SetString(PyExc_ValueError, "smooth_backward: no steps, or too many states");
        return NULL;
    }
    Py_ssize_t nn = n * n, k_count = steps - 1;
    Py_ssize_t sizes[5] = {k_count * nn, steps * n, steps * nn, k_count * n, k_count * nn};
    const char *names[5] = {"gains", "x", "p", "pred_x", "pred_p"};
    Py_buffer views[5];
    int held = 0;
    PyObject *states = NULL, *covariances = NULL;
    for (; held < 5; held++)
        if (read_buffer(objects[held], &views[held], sizes[held], names[held]) < 0)
            goto done;
    Py_ssize_t angle_count = PyTuple_GET_SIZE(angles);
    Py_ssize_t angle[MAX_STATES];
    if (angle_count > MAX_STATES) {
        PyErr_SetString(PyExc_ValueError, "smooth_backward: too many angles");
        goto done;
    }
    for (Py_ssize_t a = 0; a < angle_count; a++) {
        angle[a] = PyLong_AsSsize_t(PyTuple_GET_ITEM(angles, a));
        if (angle[a] == -1 && PyErr_Occurred())
            goto done;
        if (angle[a] < 0 || angle[a] >= n) {
            PyErr_SetString(PyExc_ValueError, "smooth_backward: an angle is not a state");
            goto done;
        }
    }
    states = PyBytes_FromStringAndSize(NULL, steps * n * (Py_ssize_t)sizeof(double));
    covariances = PyBytes_FromStringAndSize(NULL, steps * nn * (Py_ssize_t)sizeof(double));
    if (states == NULL || covariances == NULL)
        goto done;
    const double *gains = views[0].buf, *x = views[1].buf, *p = views[2].buf;
    const double *pred_x = views[3].buf, *pred_p = views[4].buf;
    double *xs = (double *)PyBytes_AS_STRING(states);
    double *ps = (double *)PyBytes_AS_STRING(covariances);
    /* numpy's temporaries are fresh arrays; these are as aligned */
    _Alignas(64) double dx[MAX_STATES], cdx[MAX_STATES];
    _Alignas(64) double d[MAX_STATES * MAX_STATES], cd[MAX_STATES * MAX_STATES];
    _Alignas(64) double cdc[MAX_STATES * MAX_STATES];
    memcpy(xs + k_count * n, x + k_count * n, n * sizeof(double));
    memcpy(ps + k_count * nn, p + k_count * nn, nn * sizeof(double));
    for (Py_ssize_t k = k_count - 1; k >= 0; k--) {
        const double *c = gains + k * nn, *later_x = xs + (k + 1) * n;
        const double *later_p = ps + (k + 1) * nn;
        double *sx = xs + k * n, *sp = ps + k * nn;
        for (Py_ssize_t i = 0; i < n; i++)
            dx[i] = later_x[i] - pred_x[k * n + i];
        for (Py_ssize_t a = 0; a < angle_count; a++)
            if (wrap(&dx[angle[a]]) < 0)
                goto fail;
        blas_gemv(COL_MAJOR, TRANS, n, n, 1.0, c, n, dx, 1, 0.0, cdx, 1);
        for (Py_ssize_t i = 0; i < n; i++)
            sx[i] = x[k * n + i] + cdx[i];
        for (Py_ssize_t a = 0; a < angle_count; a++)
            if (wrap(&sx[angle[a]]) < 0)
                goto fail;
        for (Py_ssize_t i = 0; i < nn; i++)
            d[i] = later_p[i] - pred_p[k * nn + i];
        blas_gemm(ROW_MAJOR, NO_TRANS, NO_TRANS, n, n, n, 1.0, c, n, d, n, 0.0, cd, n);
        blas_gemm(ROW_MAJOR, NO_TRANS, TRANS, n, n, n, 1.0, cd, n, c, n, 0.0, cdc, n);
        for (Py_ssize_t i = 0; i < nn; i++)
            sp[i] = p[k * nn + i] + cdc[i];
    }
    goto done;
fail:
    Py_CLEAR(states);
    Py_CLEAR(covariances);
done:
    for (int i = 0; i < held; i++)
        PyBuffer_Release(&views[i]);
    if (states == NULL || covariances == NULL) {
        Py_XDECREF(states);
        Py_XDECREF(covariances);
        return NULL;
    }
    return Py_BuildValue("(NN)", states, covariances);
}

static PyMethodDef methods[] = {
    {"configure", configure, METH_VARARGS, "Set range.py's constants."},
    {"apply_ranges", apply_ranges, METH_VARARGS, "range.py's apply_ranges loop, compiled."},
    {"predict_holonomic", predict_holonomic, METH_VARARGS, "holonomic.py's prediction."},
    {"predict_drive", predict_drive, METH_VARARGS, "differential_drive.py's prediction."},
    {"drive_imu", drive_imu, METH_VARARGS, "differential_drive.py's IMU sample, in one call."},
    {"scalar_update", scalar_update, METH_VARARGS, "update.py's scalar_update."},
    {"spreads", spreads, METH_VARARGS, "update.py's spreads_python."},
    {"update_rows", update_rows, METH_VARARGS, "update.py's update_rows_python."},
    {"drive_jacobian", drive_jacobian, METH_VARARGS, "differential_drive.py's _jacobian."},
    {"pack", pack, METH_VARARGS, "A matrix's rows as native doubles."},
    {"set_blas", set_blas, METH_VARARGS, "The BLAS routines numpy's matmul calls."},
    {"smooth_backward", smooth_backward, METH_VARARGS, "smoother.py's backward pass."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_kernel", "The EKF's hot path, compiled.", -1, methods,
};

PyMODINIT_FUNC PyInit__kernel(void) { return PyModule_Create(&module); }
