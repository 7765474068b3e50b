// Small row-major matrix operations for mope's kernels (3x3 rotations and covariances, the 2x3
// projection Jacobian), generic in the element types so that float and double callers share them.
//
// The operation order is part of the interface (the kernels' results are compared bit for bit):
// a product entry is `acc = 0; acc += a_k * b_k` for k = 0, 1, 2 in the promoted type of a * b,
// so callers whose expression has no leading zero (0 + -0 is +0) spell it out instead.
#pragma once

#include <algorithm>
#include <cmath>

namespace mope __attribute__((visibility("hidden"))) {

// C (M x N) = A (M x K) B (K x N)
template <int M, int K, int N, typename TA, typename TB, typename TC>
inline void mat_mul(const TA* A, const TB* B, TC* C) {
  for (int i = 0; i < M; ++i)
    for (int j = 0; j < N; ++j) {
      decltype(A[0] * B[0]) acc = 0;
      for (int k = 0; k < K; ++k) acc += A[i * K + k] * B[k * N + j];
      C[i * N + j] = acc;
    }
}

// C (M x N) = A (M x K) B^T, B (N x K)
template <int M, int K, int N, typename TA, typename TB, typename TC>
inline void mat_mul_bt(const TA* A, const TB* B, TC* C) {
  for (int i = 0; i < M; ++i)
    for (int j = 0; j < N; ++j) {
      decltype(A[0] * B[0]) acc = 0;
      for (int k = 0; k < K; ++k) acc += A[i * K + k] * B[j * K + k];
      C[i * N + j] = acc;
    }
}

// C (M x N) = A^T B, A (K x M), B (K x N)
template <int M, int K, int N, typename TA, typename TB, typename TC>
inline void mat_mul_at(const TA* A, const TB* B, TC* C) {
  for (int i = 0; i < M; ++i)
    for (int j = 0; j < N; ++j) {
      decltype(A[0] * B[0]) acc = 0;
      for (int k = 0; k < K; ++k) acc += A[k * M + i] * B[k * N + j];
      C[i * N + j] = acc;
    }
}

// y = R x + t (3x3 R), as ((R_i0 x0 + R_i1 x1) + R_i2 x2) + t_i
template <typename TR, typename TX, typename TT, typename TY>
inline void mat3_affine(const TR* R, const TX* x, const TT* t, TY* y) {
  for (int i = 0; i < 3; ++i) y[i] = R[i * 3] * x[0] + R[i * 3 + 1] * x[1] + R[i * 3 + 2] * x[2] + t[i];
}

// y = R^T v (3x3 R), as (R_0i v0 + R_1i v1) + R_2i v2
template <typename TR, typename TV, typename TY>
inline void mat3_tvec(const TR* R, const TV* v, TY* y) {
  for (int i = 0; i < 3; ++i) y[i] = R[i] * v[0] + R[3 + i] * v[1] + R[6 + i] * v[2];
}

// Rotation matrix R (3x3) of the quaternion q = (w, x, y, z) (any non-zero norm) and the
// normalised quaternion qn, in T arithmetic.
template <typename T>
inline void quat_to_rotmat(const float* q, T* R, T* qn) {
  const T n = std::max<T>(std::sqrt(T(q[0]) * q[0] + T(q[1]) * q[1] + T(q[2]) * q[2] + T(q[3]) * q[3]), T(1e-12));
  const T w = q[0] / n, x = q[1] / n, y = q[2] / n, z = q[3] / n;
  qn[0] = w; qn[1] = x; qn[2] = y; qn[3] = z;
  R[0] = 1 - 2 * (y * y + z * z); R[1] = 2 * (x * y - w * z);     R[2] = 2 * (x * z + w * y);
  R[3] = 2 * (x * y + w * z);     R[4] = 1 - 2 * (x * x + z * z); R[5] = 2 * (y * z - w * x);
  R[6] = 2 * (x * z - w * y);     R[7] = 2 * (y * z + w * x);     R[8] = 1 - 2 * (x * x + y * y);
}

}  // namespace mope
