"""Vector fitting: a rational model of a frequency response by pole relocation (Gustavsen and Semlyen 1999).

The model is the partial-fraction form ``f(s) = sum_i r_i / (s - p_i) + d`` with stable poles in conjugate
pairs.  Each iteration solves one linear least-squares problem for the residues of ``sigma(s) f(s)`` and of the
weighting function ``sigma(s) = sum_i rt_i / (s - p_i) + dt``, in the relaxed form of Gustavsen (2006): ``dt``
is free and the mean real part of ``sigma`` over the data is fixed to one, which keeps the problem away from
the trivial solution without forcing ``sigma(inf) = 1``.  The zeros of ``sigma`` are the new poles: the
eigenvalues of ``A - b rt^T / dt`` for a real realisation ``(A, b)`` of the pole set (a pair as a 2x2 block).
Unstable zeros are reflected into the left half-plane, complex ones kept as exact conjugate pairs.  With the
poles fixed, the residues and ``d`` of ``f`` follow by linear least squares (:func:`fit_residues`).

Everything works in a real basis: a real pole ``a`` gives the column ``1/(s - a)``, a pair ``a +- jb`` the two
columns ``1/(s - p) + 1/(s - p*)`` and ``j/(s - p) - j/(s - p*)``, whose coefficients are the real and the
imaginary part of the residue of ``p``.  Columns are scaled to unit norm before the QR (the basis spans
decades of frequency).

References
----------
B. Gustavsen and A. Semlyen, "Rational approximation of frequency domain responses by vector fitting",
IEEE Trans. Power Delivery 14(3), 1999.  B. Gustavsen, "Improving the pole relocating properties of vector
fitting", IEEE Trans. Power Delivery 21(3), 2006.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: a root whose imaginary part is below this fraction of its magnitude is real
REAL_TOL = 1e-9
#: starting poles: real part = -STARTING_DAMPING x imaginary part (Gustavsen's 1/100)
STARTING_DAMPING = 0.01


@dataclass(frozen=True)
class VectorFit:
    """A rational model ``sum_i r_i / (s - p_i) + d`` fitted to a frequency response.

    Attributes
    ----------
    poles : ndarray of complex, shape (n,)
        Stable, a complex pole directly followed by its conjugate, real poles last.
    residues : ndarray of complex, shape (n,)
        The residue of each pole (conjugate pairs have conjugate residues).
    d : float
        The constant term.
    cost : float
        The weighted sum of squared errors of the final residue fit.
    """

    poles: np.ndarray
    residues: np.ndarray
    d: float
    cost: float

    def __call__(self, s) -> np.ndarray:
        s = np.asarray(s, dtype=complex)
        return np.sum(self.residues[None, :] / (s[:, None] - self.poles[None, :]), axis=1) + self.d

    def static_gain(self) -> float:
        """``f(0)``: the model extrapolated to s = 0."""
        return float(np.real(np.sum(-self.residues / self.poles)) + self.d)

    def zeros(self, max_magnitude: float = np.inf) -> np.ndarray:
        """Zeros of ``f`` with ``|z| <= max_magnitude`` (conjugate-closed).

        The finite generalised eigenvalues of the pencil ``([[A, b], [c, d]], [[I, 0], [0, 0]])`` of a real
        realisation: for ``d != 0`` those of ``A - b c / d``, for ``d == 0`` the finite zeros of a strictly
        proper model, without forming a polynomial (ill-conditioned at 24 poles).
        """
        from scipy.linalg import eigvals

        amat, bvec = real_realisation(self.poles)
        c = _real_coefficients(self.poles, self.residues)
        n = amat.shape[0]
        big = np.zeros((n + 1, n + 1))
        big[:n, :n], big[:n, n], big[n, :n], big[n, n] = amat, bvec, c, self.d
        e = np.zeros((n + 1, n + 1))
        e[:n, :n] = np.eye(n)
        with np.errstate(all="ignore"):
            z = eigvals(big, e)
        z = z[np.isfinite(z)]
        z = z[np.abs(z) <= max_magnitude]
        return conjugate_closed(z)


def real_realisation(poles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(A, b)`` with ``(sI - A)^-1 b`` the real basis columns of the module docstring, in pole order."""
    n = poles.size
    amat, bvec = np.zeros((n, n)), np.zeros(n)
    k = 0
    for p in poles:
        if p.imag < 0:
            continue
        if p.imag == 0:
            amat[k, k], bvec[k] = p.real, 1.0
            k += 1
        else:
            amat[k:k + 2, k:k + 2] = [[p.real, p.imag], [-p.imag, p.real]]
            bvec[k] = 2.0
            k += 2
    return amat, bvec


def _real_coefficients(poles: np.ndarray, residues: np.ndarray) -> np.ndarray:
    """The basis coefficients ``[Re r, Im r]`` per pair, ``r`` per real pole: the inverse of :func:`_residues`."""
    out = []
    for p, r in zip(poles, residues):
        if p.imag < 0:
            continue
        out += [r.real, r.imag] if p.imag > 0 else [r.real]
    return np.array(out, dtype=float)


def _residues(poles: np.ndarray, coef: np.ndarray) -> np.ndarray:
    """Complex residues of each pole from the real basis coefficients."""
    out, k = [], 0
    for p in poles:
        if p.imag < 0:
            continue
        if p.imag == 0:
            out.append(complex(coef[k]))
            k += 1
        else:
            r = complex(coef[k], coef[k + 1])
            out += [r, r.conjugate()]
            k += 2
    return np.array(out, dtype=complex)


def basis(s: np.ndarray, poles: np.ndarray) -> np.ndarray:
    """The real partial-fraction basis (module docstring) at ``s``, shape (M, n)."""
    cols = []
    for p in poles:
        if p.imag < 0:
            continue
        if p.imag == 0:
            cols.append(1.0 / (s - p))
        else:
            a, b = 1.0 / (s - p), 1.0 / (s - p.conjugate())
            cols += [a + b, 1j * (a - b)]
    return np.column_stack(cols) if cols else np.zeros((s.size, 0), dtype=complex)


def conjugate_closed(roots: np.ndarray, stable: bool = False) -> np.ndarray:
    """Roots as exact conjugate pairs (upper member first) then reals; ``stable`` reflects RHP ones."""
    roots = np.asarray(roots, dtype=complex)
    if stable:
        roots = np.where(roots.real > 0, -roots.real + 1j * roots.imag, roots)
        # a pole on the imaginary axis: a little damping so that the parametrisation has a finite log-damping
        tiny = roots.real == 0
        roots = np.where(tiny, -1e-6 * np.abs(roots) - 1e-300 + 1j * roots.imag, roots)
    upper = sorted((r for r in roots if r.imag > REAL_TOL * abs(r)), key=abs)
    lower = sorted((r for r in roots if r.imag < -REAL_TOL * abs(r)), key=abs)
    reals = sorted((complex(r.real) for r in roots if abs(r.imag) <= REAL_TOL * abs(r)), key=abs)
    out = []
    for r in upper:
        # pair each upper root with its nearest lower one; the mean makes them exact conjugates
        if lower:
            j = int(np.argmin([abs(q - r.conjugate()) for q in lower]))
            m = 0.5 * (r + lower.pop(j).conjugate())
        else:
            m = r
        out += [m, m.conjugate()]
    for r in lower:                      # unpaired lower roots: their own conjugate
        out += [r.conjugate(), r]
    out += reals
    return np.array(out[: max(roots.size, 0)] if len(out) <= roots.size else out, dtype=complex)


def starting_poles(omega_lo: float, omega_hi: float, n_poles: int, peaks=()) -> np.ndarray:
    """Gustavsen's starting poles: lightly damped pairs log-spaced over the band, the first at ``peaks``.

    ``peaks`` (rad/s, most prominent first) place pairs at visible resonances; an odd count adds a real
    pole at the band's geometric centre.
    """
    n_pairs = n_poles // 2
    peaks = np.asarray(list(peaks), dtype=float)[:n_pairs]
    rest = n_pairs - peaks.size
    spread = np.geomspace(omega_lo, omega_hi, rest) if rest > 1 else np.full(rest, np.sqrt(omega_lo * omega_hi))
    im = np.concatenate([peaks, spread])
    poles = [q for b in im for q in (complex(-STARTING_DAMPING * b, b), complex(-STARTING_DAMPING * b, -b))]
    if n_poles % 2:
        poles.append(complex(-np.sqrt(omega_lo * omega_hi)))
    return np.array(poles, dtype=complex)


def _lstsq(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least squares by the project's compiled Householder QR of the column-scaled matrix."""
    from piezo_ident.identify.dynamics.rational import least_squares_qr

    return least_squares_qr(a, b)


def relocate(s: np.ndarray, f: np.ndarray, weight: np.ndarray, poles: np.ndarray, iterations: int = 6,
             omega_max: float | None = None) -> np.ndarray:
    """Poles after ``iterations`` relaxed vector-fitting relocations (module docstring).

    Parameters
    ----------
    s : ndarray of complex, shape (M,)
        ``j omega`` of the data.
    f : ndarray of complex, shape (M,)
        The response.
    weight : ndarray, shape (M,)
        Weight of each equation (``1 / |f|`` for a relative error).
    poles : ndarray of complex
        Starting poles (conjugate-closed).
    iterations : int
    omega_max : float, optional
        Poles beyond this magnitude are pulled back onto it (the data cannot place them).

    Returns
    -------
    ndarray of complex
        Stable, conjugate-closed poles.
    """
    m = s.size
    w = weight[:, None]
    for _ in range(iterations):
        phi = basis(s, poles)
        n = phi.shape[1]
        rows = np.column_stack([phi, np.ones(m), -f[:, None] * phi, -f]) * w
        relax = np.zeros(2 * n + 2)
        relax[n + 1:2 * n + 1] = np.sum(phi.real, axis=0) / m
        relax[-1] = 1.0
        # the relaxation row weighs like the data: its scale is that of a typical equation
        row_w = float(np.sqrt(np.mean(np.abs(weight * f) ** 2)) * np.sqrt(m))
        a = np.vstack([rows.real, rows.imag, row_w * relax])
        b = np.zeros(2 * m + 1)
        b[-1] = row_w
        sol = _lstsq(a, b)
        dt = sol[-1]
        if not abs(dt) > 1e-8:
            dt = 1e-8 if dt >= 0 else -1e-8
        ct = sol[n + 1: 2 * n + 1]
        amat, bvec = real_realisation(poles)
        new = np.linalg.eigvals(amat - np.outer(bvec, ct) / dt)
        if not np.all(np.isfinite(new)):
            break
        new = conjugate_closed(new, stable=True)
        if omega_max is not None:
            big = np.abs(new) > omega_max
            new[big] = new[big] / np.abs(new[big]) * omega_max
        poles = new
    return poles


def degree_constraints(poles: np.ndarray, relative_degree: int, scale: float) -> np.ndarray:
    """Rows ``C`` with ``C x = 0`` for a strictly proper model of relative degree >= ``relative_degree``.

    ``sum_i r_i / (s - p_i) = sum_k s^-(k+1) sum_i r_i p_i^k``: relative degree ``m`` needs
    ``sum_i r_i p_i^k = 0`` for ``k = 0 .. m - 2`` (with ``d = 0``); in the real basis a pair's row is
    ``2 (Re p^k, -Im p^k)``.  Powers are of ``p / scale``.
    """
    rows = []
    for k in range(max(relative_degree - 1, 0)):
        row = []
        for p in poles:
            if p.imag < 0:
                continue
            q = (p / scale) ** k
            row += [2.0 * q.real, -2.0 * q.imag] if p.imag > 0 else [q.real]
        rows.append(row)
    n = int(sum(1 for p in poles if p.imag >= 0) + sum(1 for p in poles if p.imag > 0))
    return np.array(rows, dtype=float).reshape(len(rows), n)


def fit_residues(s: np.ndarray, f: np.ndarray, weight: np.ndarray, poles: np.ndarray,
                 constant: bool = True, relative_degree: int = 0, scale: float = 1.0) -> VectorFit:
    """Residues (and ``d``) of ``f`` for fixed poles by weighted linear least squares.

    ``relative_degree`` >= 1 drops ``d``; >= 2 also constrains the residues (:func:`degree_constraints`),
    so that the model has ``n - relative_degree`` zeros.
    """
    phi = basis(s, poles)
    constant = constant and relative_degree == 0
    cols = [phi, np.ones((s.size, 1))] if constant else [phi]
    rows = np.column_stack(cols) * weight[:, None]
    a = np.vstack([rows.real, rows.imag])
    b = np.concatenate([(weight * f).real, (weight * f).imag])
    n = phi.shape[1]
    c = degree_constraints(poles, relative_degree, scale)
    if c.shape[0]:
        if c.shape[0] >= n:
            x = np.zeros(n)
        else:
            _, sv, vt = np.linalg.svd(c)
            null = vt[c.shape[0]:].T                      # basis of C x = 0
            x = null @ _lstsq(a @ null, b)
    else:
        x = _lstsq(a, b)
    cost = float(np.sum((a @ x - b) ** 2))
    return VectorFit(poles=poles, residues=_residues(poles, x[:n]), d=float(x[n]) if constant else 0.0, cost=cost)


def vector_fit(s: np.ndarray, f: np.ndarray, weight: np.ndarray, n_poles: int, *, iterations: int = 8,
               peaks=(), poles=None, omega_max: float | None = None) -> VectorFit:
    """Vector fitting of ``n_poles`` poles: relocation from :func:`starting_poles` (or ``poles``), then residues.

    Parameters
    ----------
    s, f, weight
        As :func:`relocate`.
    n_poles : int
        Number of poles (ignored when ``poles`` is given).
    iterations : int
        Relocation iterations.
    peaks : sequence of float
        Resonance frequencies (rad/s) to start pole pairs at.
    poles : ndarray of complex, optional
        Starting poles instead of :func:`starting_poles`.
    omega_max : float, optional
        See :func:`relocate`.

    Returns
    -------
    VectorFit
    """
    w_abs = np.abs(s.imag)
    if poles is None:
        poles = starting_poles(float(w_abs.min()), float(w_abs.max()), n_poles, peaks)
    poles = relocate(s, f, weight, np.asarray(poles, dtype=complex), iterations, omega_max)
    return fit_residues(s, f, weight, poles)


def residue_costs(s: np.ndarray, f: np.ndarray, weight: np.ndarray, poles: np.ndarray, degrees, scale: float
                  ) -> list[float]:
    """The cost of :func:`fit_residues` for each relative degree of ``degrees``, from one QR.

    With ``A = Q R`` (columns: the basis and the constant), a constrained problem ``min |A N y - b|`` is
    ``|b|^2 - |Q^T b|^2 + min |R N y - Q^T b|^2``: one small problem per degree.
    """
    phi = basis(s, poles)
    n = phi.shape[1]
    rows = np.column_stack([phi, np.ones(s.size)]) * weight[:, None]
    a = np.vstack([rows.real, rows.imag])
    b = np.concatenate([(weight * f).real, (weight * f).imag])
    col = np.linalg.norm(a, axis=0)
    col[col == 0] = 1.0
    q, r = np.linalg.qr(a / col)
    qb = q.T @ b
    base = float(b @ b - qb @ qb)
    out = []
    for m in degrees:
        c = degree_constraints(poles, m, scale)
        if m >= 1:
            c = np.vstack([np.hstack([c, np.zeros((c.shape[0], 1))]), np.eye(1, n + 1, n)])
        else:
            c = np.zeros((0, n + 1))
        c = c / col[None, :] if c.size else c                 # the constraints on the scaled unknowns
        if c.shape[0] >= n + 1:
            out.append(float(b @ b))
            continue
        if c.shape[0]:
            _, _, vt = np.linalg.svd(c)
            null = vt[c.shape[0]:].T
        else:
            null = np.eye(n + 1)
        rn = r @ null
        y = np.linalg.lstsq(rn, qb, rcond=1e-13)[0]
        out.append(base + float(np.sum((rn @ y - qb) ** 2)))
    return out


def resonance_peaks(omega: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Frequencies (rad/s) of resonance peaks of ``|h|``, most prominent first.

    A peak is a local maximum of ``log|h|`` standing more than 0.3 (35 %) and four times the point-to-point
    scatter above the running median over the neighbouring tenth of the points: lightly damped modes,
    which vector fitting started from poles spread over the band can miss where the data are noisy.
    """
    m = np.log(np.abs(h))
    n = m.size
    k = max(3, n // 20)
    pad = np.concatenate([np.full(k, m[0]), m, np.full(k, m[-1])])
    windows = np.lib.stride_tricks.sliding_window_view(pad, 2 * k + 1)
    prom = m - np.median(windows, axis=1)
    scatter = np.median(np.abs(np.diff(m, 2))) / 0.6745 / np.sqrt(6.0) if n > 3 else 0.0
    is_max = np.r_[False, (m[1:-1] > m[:-2]) & (m[1:-1] >= m[2:]), False]
    found = np.flatnonzero(is_max & (prom > max(0.3, 4.0 * scatter)))
    return omega[found[np.argsort(-prom[found])]]
