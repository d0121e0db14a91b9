# The compiled hot path (_kernel.c); see augbot/estimators/kalman/compiled.py.

def configure(
    too_close_m: float,
    log_2pi: float,
    outlier_density: float,
    alpha: float,
    clip: float,
    floor_var: float,
    ceiling_var: float,
    /,
) -> None: ...
def apply_ranges(
    state: list[float],
    cov: list[list[float]],
    ranges: list[tuple[float, float, float, float]],
    noise: float,
    gate2: float,
    huber_k: float,
    scoring: bool,
    loglik: float,
    height: float,
    z_index: int,
    offset_index: int,
    learning: bool,
    learnt_var: float,
    learnt_least: float,
    /,
) -> tuple[list[float], list[list[float]], list[bool], float, int, int, int, float, bool]: ...
def predict_holonomic(
    state: list[float],
    cov: list[list[float]],
    dt: float,
    pairs: tuple[tuple[int, int], ...],
    q: float,
    offset_index: int,
    offset_q: float,
    /,
) -> list[list[float]]: ...
def predict_drive(
    state: list[float],
    cov: list[list[float]],
    dt: float,
    use_accel: bool,
    accel: float,
    qa: float,
    qt: float,
    offset_index: int,
    offset_q: float,
    bias_index: int,
    bias_q: float,
    /,
) -> list[list[float]]: ...

#: A traced step's packs: closed state and covariance, transition, predicted state and covariance.
Packs = tuple[bytes, bytes, bytes, bytes, bytes]

def drive_imu(
    state: list[float],
    cov: list[list[float]],
    dt: float,
    use_accel: bool,
    accel: float,
    qa: float,
    qt: float,
    offset_index: int,
    offset_q: float,
    bias_index: int,
    bias_q: float,
    traced: bool,
    fuse: bool,
    yaw: float,
    heading_var: float,
    bias_max: float,
    /,
) -> tuple[list[float], list[list[float]], Packs | None] | None: ...
def drive_jacobian(c: float, s: float, speed: float, dt: float, n: int, /) -> list[list[float]]: ...
def pack(rows: list[list[float]], width: int, /) -> bytes: ...
def scalar_update(
    state: list[float],
    cov: list[list[float]],
    ph: list[float],
    variance: float,
    innovation: float,
    /,
) -> tuple[list[float], list[list[float]]]: ...
def spreads(cov: list[list[float]], rows: list[list[float]], /) -> list[float]: ...
def update_rows(
    state: list[float],
    cov: list[list[float]],
    rows: list[list[float]],
    innovations: list[float],
    variances: list[float],
    /,
) -> tuple[list[float], list[list[float]]]: ...
def set_blas(gemv: int, gemm: int, /) -> None: ...
def smooth_backward(
    gains: object,
    x: object,
    p: object,
    pred_x: object,
    pred_p: object,
    steps: int,
    n: int,
    angles: tuple[int, ...],
    /,
) -> tuple[bytes, bytes]: ...
