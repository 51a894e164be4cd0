// CPU inference kernels of the network (float32 arithmetic, no autograd), built on first use
// by aacvp_cli/network/cpu_kernels.py. Each replaces a chain of tensor operations whose
// intermediate tensors cost more than their arithmetic.
//
// gwc_accumulate: fused plane sweep + group-wise correlation. For every reference pixel
// (x, y) of a tile and every hypothesis depth d of it, project the pixel centre
// (x + 0.5 + ox, y + 0.5 + oy) into one source view, sample the source features bilinearly
// there (grid_sample's align_corners=False, border padding) and add the group-wise
// correlation with the reference feature to `total`, and 1 to `count`, where the projection
// is in front of the source and inside its image. Nothing of size C x D x H x W is
// materialised; the result equals warp_features + group_correlation.
// Shapes: ref (B, H, W, C) and src (B, Hs, Ws, C) contiguous (NHWC); rot (B, 3, 3),
// trans (B, 3); depth (B, D, H, W); total (B, D, H, W, G) (channels-last) and
// count (B, D, H, W), updated.
//
// local_attention: the local self-attention of attention.py after its 1x1 projections.
// Shapes: qkv (B, H, W, 3C) contiguous (query, key, value channels); rel (k * k, C) float32
// relative embedding; -> (B, H, W, C) in qkv's dtype. Neighbours outside the image are left
// out of the softmax.
//
// conv3d_single: a 3x3x3 convolution (zero padding) to one output channel.
// Shapes: x (B, D, H, W, C) contiguous float32 (channels-last); weight (27, C), taps in
// (kd, kh, kw) order; -> (B, D, H, W).
#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <cmath>
#include <cstring>
#include <vector>

// CT, GT > 0: channel and group counts known at compile time (the loops vectorise); 0: read
// them from the tensors.
template <int64_t CT, int64_t GT>
void accumulate(const torch::Tensor& ref, const torch::Tensor& src, const torch::Tensor& rot,
                const torch::Tensor& trans, const torch::Tensor& depth, torch::Tensor total,
                torch::Tensor count, int64_t offset_x, int64_t offset_y) {
  TORCH_CHECK(ref.is_contiguous() && src.is_contiguous() && depth.is_contiguous() &&
              total.is_contiguous() && count.is_contiguous(), "contiguous tensors expected");
  const int64_t B = depth.size(0), D = depth.size(1), H = depth.size(2), W = depth.size(3);
  const int64_t C = CT > 0 ? CT : ref.size(3), G = GT > 0 ? GT : total.size(4);
  const int64_t Hs = src.size(1), Ws = src.size(2);
  const int64_t CG = C / G;
  TORCH_CHECK(C % G == 0 && G <= 16, "channels must divide into at most 16 groups");
  const float* ref_p = ref.data_ptr<float>();
  const float* src_p = src.data_ptr<float>();
  const float* depth_p = depth.data_ptr<float>();
  float* total_p = total.data_ptr<float>();
  float* count_p = count.data_ptr<float>();
  auto rot_a = rot.accessor<float, 3>();
  auto trans_a = trans.accessor<float, 2>();
  const float inv_cg = 1.0f / static_cast<float>(CG);
  const int64_t plane = H * W;
  at::parallel_for(0, B * H, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> rays(3 * W);
    float corr[16];
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y = row % H;
      const float py = static_cast<float>(y + offset_y) + 0.5f;
      for (int64_t x = 0; x < W; ++x) {
        const float px = static_cast<float>(x + offset_x) + 0.5f;
        for (int64_t i = 0; i < 3; ++i) {
          rays[3 * x + i] = rot_a[b][i][0] * px + rot_a[b][i][1] * py + rot_a[b][i][2];
        }
      }
      const float t0 = trans_a[b][0], t1 = trans_a[b][1], t2 = trans_a[b][2];
      const float* src_b = src_p + b * Hs * Ws * C;
      const float* ref_row = ref_p + (b * H + y) * W * C;
      for (int64_t d = 0; d < D; ++d) {
        const int64_t base = (b * D + d) * plane + y * W;
        const float* depth_row = depth_p + base;
        float* count_row = count_p + base;
        for (int64_t x = 0; x < W; ++x) {
          const float z_d = depth_row[x];
          const float z = rays[3 * x + 2] * z_d + t2;
          if (!(z > 1e-6f)) continue;
          const float inv_z = 1.0f / z;
          const float u = (rays[3 * x] * z_d + t0) * inv_z;
          const float v = (rays[3 * x + 1] * z_d + t1) * inv_z;
          if (!(u >= 0.0f && u <= static_cast<float>(Ws) && v >= 0.0f &&
                v <= static_cast<float>(Hs))) continue;
          // grid_sample, align_corners=False, border padding: index = coordinate - 0.5,
          // clipped to [0, size - 1].
          const float sx = std::fmin(std::fmax(u - 0.5f, 0.0f), static_cast<float>(Ws - 1));
          const float sy = std::fmin(std::fmax(v - 0.5f, 0.0f), static_cast<float>(Hs - 1));
          const int64_t x0 = static_cast<int64_t>(sx), y0 = static_cast<int64_t>(sy);
          const float wx = sx - static_cast<float>(x0), wy = sy - static_cast<float>(y0);
          const int64_t x1 = x0 + 1 < Ws ? x0 + 1 : x0;
          const int64_t y1 = y0 + 1 < Hs ? y0 + 1 : y0;
          const float w00 = (1.0f - wx) * (1.0f - wy), w01 = wx * (1.0f - wy);
          const float w10 = (1.0f - wx) * wy, w11 = wx * wy;
          const float* c00 = src_b + (y0 * Ws + x0) * C;
          const float* c01 = src_b + (y0 * Ws + x1) * C;
          const float* c10 = src_b + (y1 * Ws + x0) * C;
          const float* c11 = src_b + (y1 * Ws + x1) * C;
          const float* f_ref = ref_row + x * C;
          float prod[64];
          for (int64_t k = 0; k < C; ++k) {
            prod[k] = f_ref[k] * (w00 * c00[k] + w01 * c01[k] + w10 * c10[k] + w11 * c11[k]);
          }
          for (int64_t g = 0; g < G; ++g) {
            float acc = 0.0f;
#pragma omp simd reduction(+ : acc)
            for (int64_t k = g * CG; k < (g + 1) * CG; ++k) acc += prod[k];
            corr[g] = acc * inv_cg;
          }
          float* out = total_p + (base + x) * G;
          for (int64_t g = 0; g < G; ++g) out[g] += corr[g];
          count_row[x] += 1.0f;
        }
      }
    }
  });
}

void gwc_accumulate(const torch::Tensor& ref, const torch::Tensor& src, const torch::Tensor& rot,
                    const torch::Tensor& trans, const torch::Tensor& depth, torch::Tensor total,
                    torch::Tensor count, int64_t offset_x, int64_t offset_y) {
  TORCH_CHECK(ref.size(3) <= 64, "at most 64 channels");
  if (ref.size(3) == 16 && total.size(4) == 4) {
    accumulate<16, 4>(ref, src, rot, trans, depth, total, count, offset_x, offset_y);
  } else {
    accumulate<0, 0>(ref, src, rot, trans, depth, total, count, offset_x, offset_y);
  }
}

// CT, HT, KT > 0: channels, heads and kernel size known at compile time; 0: from the call.
template <typename scalar_t, int64_t CT, int64_t HT, int64_t KT>
void attention_impl(const torch::Tensor& qkv, const torch::Tensor& rel, torch::Tensor out,
                    int64_t kernel_arg, int64_t heads_arg) {
  const int64_t B = qkv.size(0), H = qkv.size(1), W = qkv.size(2);
  const int64_t C = CT > 0 ? CT : qkv.size(3) / 3, heads = HT > 0 ? HT : heads_arg;
  const int64_t kernel = KT > 0 ? KT : kernel_arg;
  const int64_t CG = C / heads, N = kernel * kernel, pad = kernel / 2;
  const scalar_t* qkv_p = qkv.data_ptr<scalar_t>();
  const float* rel_p = rel.data_ptr<float>();
  scalar_t* out_p = out.data_ptr<scalar_t>();
  at::parallel_for(0, B * H, 1, [&](int64_t begin, int64_t end) {
    float q[64], logits[256], acc[64];
    bool inside[64];
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y = row % H;
      for (int64_t x = 0; x < W; ++x) {
        const scalar_t* here = qkv_p + ((b * H + y) * W + x) * 3 * C;
        for (int64_t c = 0; c < C; ++c) q[c] = static_cast<float>(here[c]);
        for (int64_t n = 0; n < N; ++n) {
          const int64_t yy = y + n / kernel - pad, xx = x + n % kernel - pad;
          inside[n] = yy >= 0 && yy < H && xx >= 0 && xx < W;
          if (!inside[n]) continue;
          const scalar_t* key = qkv_p + ((b * H + yy) * W + xx) * 3 * C + C;
          const float* rel_n = rel_p + n * C;
          for (int64_t h = 0; h < heads; ++h) {
            float sum = 0.0f;
#pragma omp simd reduction(+ : sum)
            for (int64_t c = h * CG; c < (h + 1) * CG; ++c) {
              sum += q[c] * (static_cast<float>(key[c]) + rel_n[c]);
            }
            logits[h * N + n] = sum;
          }
        }
        for (int64_t c = 0; c < C; ++c) acc[c] = 0.0f;
        for (int64_t h = 0; h < heads; ++h) {
          float top = -INFINITY;
          for (int64_t n = 0; n < N; ++n) {
            if (inside[n] && logits[h * N + n] > top) top = logits[h * N + n];
          }
          float norm = 0.0f;
          for (int64_t n = 0; n < N; ++n) {
            // exp(-80) and below count as 0: no denormals (they make the loop 3-4x slower)
            const float diff = logits[h * N + n] - top;
            const float e = inside[n] && diff > -80.0f ? std::exp(diff) : 0.0f;
            logits[h * N + n] = e;
            norm += e;
          }
          const float inv = 1.0f / norm;
          for (int64_t n = 0; n < N; ++n) {
            if (!inside[n]) continue;
            const int64_t yy = y + n / kernel - pad, xx = x + n % kernel - pad;
            const scalar_t* value = qkv_p + ((b * H + yy) * W + xx) * 3 * C + 2 * C;
            const float weight = logits[h * N + n] * inv;
#pragma omp simd
            for (int64_t c = h * CG; c < (h + 1) * CG; ++c) {
              acc[c] += weight * static_cast<float>(value[c]);
            }
          }
        }
        scalar_t* o = out_p + ((b * H + y) * W + x) * C;
        for (int64_t c = 0; c < C; ++c) o[c] = static_cast<scalar_t>(acc[c]);
      }
    }
  });
}

torch::Tensor local_attention(const torch::Tensor& qkv, const torch::Tensor& rel,
                              int64_t kernel, int64_t heads) {
  TORCH_CHECK(qkv.is_contiguous() && rel.is_contiguous(), "contiguous tensors expected");
  TORCH_CHECK(qkv.size(3) % (3 * heads) == 0 && kernel % 2 == 1, "bad attention shapes");
  TORCH_CHECK(qkv.size(3) <= 192 && kernel <= 7 && heads * kernel * kernel <= 256,
              "at most 64 channels, kernel 7 and 256 logits");
  TORCH_CHECK(rel.scalar_type() == torch::kFloat32, "rel must be float32");
  auto out = torch::empty({qkv.size(0), qkv.size(1), qkv.size(2), qkv.size(3) / 3},
                          qkv.options());
  const bool usual = qkv.size(3) == 48 && heads == 1 && kernel == 3;  // the paper's layer
  AT_DISPATCH_FLOATING_TYPES_AND(at::kBFloat16, qkv.scalar_type(), "local_attention", [&] {
    if (usual) {
      attention_impl<scalar_t, 16, 1, 3>(qkv, rel, out, kernel, heads);
    } else {
      attention_impl<scalar_t, 0, 0, 0>(qkv, rel, out, kernel, heads);
    }
  });
  return out;
}

// A 3x3x3 convolution (zero padding, stride 1) with one output channel, on a channels-last
// volume: each output voxel sums its 27 neighbours' C-channel dot products with the weight.
// oneDNN runs this layer (the U-Net's logits) at a few GFLOP/s. The generic path keeps one
// accumulator of C floats per voxel; for C = 16 four neighbouring voxels of a row share each
// tap's weights (eight 8-float vector accumulators, GCC / Clang vector extensions), and only
// the row's two end voxels take the generic path.
typedef float v8f __attribute__((vector_size(32)));

static inline v8f load8(const float* p) {
  v8f v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}

static inline float lanes_sum(v8f v) {
  float s = 0.0f;
  for (int i = 0; i < 8; ++i) s += v[i];
  return s;
}

// The input rows (d + kd - 1, h + kh - 1) around output row `row` = (b, d, h) that lie inside
// the volume, and the weights of each one's three taps (3 x C floats, kw = 0, 1, 2); returns
// how many (at most 9): rows outside are the zero padding.
static int row_neighbours(const float* x_p, const float* w_p, int64_t row, int64_t D,
                          int64_t H, int64_t W, int64_t C, const float* lines[9],
                          const float* taps[9]) {
  const int64_t h = row % H, d = (row / H) % D, b = row / (H * D);
  int n = 0;
  for (int64_t kd = 0; kd < 3; ++kd) {
    const int64_t dd = d + kd - 1;
    if (dd < 0 || dd >= D) continue;
    for (int64_t kh = 0; kh < 3; ++kh) {
      const int64_t hh = h + kh - 1;
      if (hh < 0 || hh >= H) continue;
      lines[n] = x_p + ((b * D + dd) * H + hh) * W * C;
      taps[n++] = w_p + (kd * 3 + kh) * 3 * C;
    }
  }
  return n;
}

// Output voxel w of a row from its neighbour rows (``row_neighbours``), the row's ends
// zero-padded; `acc` is scratch for C floats.
static inline float voxel_sum(const float* const* lines, const float* const* taps, int n,
                              int64_t w, int64_t W, int64_t C, float* acc) {
  for (int64_t c = 0; c < C; ++c) acc[c] = 0.0f;
  for (int l = 0; l < n; ++l) {
    for (int64_t kw = 0; kw < 3; ++kw) {
      const int64_t ww = w + kw - 1;
      if (ww < 0 || ww >= W) continue;
      const float* px = lines[l] + ww * C;
      const float* wt = taps[l] + kw * C;
#pragma omp simd
      for (int64_t c = 0; c < C; ++c) acc[c] += px[c] * wt[c];
    }
  }
  float sum = 0.0f;
  for (int64_t c = 0; c < C; ++c) sum += acc[c];
  return sum;
}

void conv_single_generic(const torch::Tensor& x, const torch::Tensor& weight, double bias,
                         torch::Tensor out) {
  const int64_t B = x.size(0), D = x.size(1), H = x.size(2), W = x.size(3), C = x.size(4);
  const float* x_p = x.data_ptr<float>();
  const float* w_p = weight.data_ptr<float>();
  float* out_p = out.data_ptr<float>();
  const float b0 = static_cast<float>(bias);
  at::parallel_for(0, B * D * H, 1, [&](int64_t begin, int64_t end) {
    float acc[64];
    const float* lines[9];
    const float* taps[9];
    for (int64_t row = begin; row < end; ++row) {
      const int n = row_neighbours(x_p, w_p, row, D, H, W, C, lines, taps);
      for (int64_t w = 0; w < W; ++w) {
        out_p[row * W + w] = voxel_sum(lines, taps, n, w, W, C, acc) + b0;
      }
    }
  });
}

void conv_single_16(const torch::Tensor& x, const torch::Tensor& weight, double bias,
                    torch::Tensor out) {
  constexpr int64_t C = 16, BLOCK = 4;
  const int64_t B = x.size(0), D = x.size(1), H = x.size(2), W = x.size(3);
  const float* x_p = x.data_ptr<float>();
  const float* w_p = weight.data_ptr<float>();
  float* out_p = out.data_ptr<float>();
  const float b0 = static_cast<float>(bias);
  at::parallel_for(0, B * D * H, 1, [&](int64_t begin, int64_t end) {
    float acc[C];
    const float* lines[9];
    const float* taps[9];
    for (int64_t row = begin; row < end; ++row) {
      const int n = row_neighbours(x_p, w_p, row, D, H, W, C, lines, taps);
      float* o = out_p + row * W;
      o[0] = voxel_sum(lines, taps, n, 0, W, C, acc) + b0;
      int64_t w = 1;
      for (; w + BLOCK <= W - 1; w += BLOCK) {  // every neighbour inside the row
        v8f lo[BLOCK] = {}, hi[BLOCK] = {};
        for (int l = 0; l < n; ++l) {
          for (int64_t kw = 0; kw < 3; ++kw) {
            const v8f wlo = load8(taps[l] + kw * C), whi = load8(taps[l] + kw * C + 8);
            const float* px = lines[l] + (w + kw - 1) * C;
            for (int64_t j = 0; j < BLOCK; ++j) {
              lo[j] += load8(px + j * C) * wlo;
              hi[j] += load8(px + j * C + 8) * whi;
            }
          }
        }
        for (int64_t j = 0; j < BLOCK; ++j) o[w + j] = lanes_sum(lo[j] + hi[j]) + b0;
      }
      for (; w < W; ++w) o[w] = voxel_sum(lines, taps, n, w, W, C, acc) + b0;
    }
  });
}

torch::Tensor conv3d_single(const torch::Tensor& x, const torch::Tensor& weight, double bias) {
  TORCH_CHECK(x.dim() == 5 && x.is_contiguous() && weight.is_contiguous(),
              "contiguous (B, D, H, W, C) volume and (27, C) weight expected");
  TORCH_CHECK(x.scalar_type() == torch::kFloat32 && weight.scalar_type() == torch::kFloat32,
              "float32 expected");
  TORCH_CHECK(x.size(4) <= 64 && weight.size(0) == 27 && weight.size(1) == x.size(4),
              "at most 64 channels and a 3x3x3 kernel");
  auto out = torch::empty({x.size(0), x.size(1), x.size(2), x.size(3)}, x.options());
  if (x.size(4) == 16) {
    conv_single_16(x, weight, bias, out);
  } else {
    conv_single_generic(x, weight, bias, out);
  }
  return out;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("gwc_accumulate", &gwc_accumulate, "fused plane sweep + group-wise correlation");
  m.def("local_attention", &local_attention, "local self-attention after the projections");
  m.def("conv3d_single", &conv3d_single, "3x3x3 convolution to one channel, channels-last");
}
