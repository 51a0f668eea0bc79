// FSGM's high-pass filter `frm.HPF` (jfd3_spec.md §2.3.2), per channel of a [C, H, W] map:
//
//   HF = Re( IDFT2( M ⊙ DFT2(x) ) ),  the two orthonormal transforms together scaled by 1/(H·W)
//   r[ky,kx] = sqrt(fy² + fx²) (float32),  fy = fftfreq(H)[ky],  fx = fftfreq(W)[kx]
//   fftfreq(n)[k] = float(k)·float(1/n) for k < ceil(n/2), float(k − n)·float(1/n) otherwise
//   M = 1[r ≥ σ(cutoff)]                          "hard" (official; cutoff gets no gradient)
//   M = σ((r − σ(cutoff)) / temperature)          "soft" (our training variant, metadata `hpf`)
//
// The radius map comes from the runtime (H, W), so any size works; at 160×160 it is bit-identical
// to the official `freq_radius` buffer.
//
// Fast path (HighPassFilter): the exact band-limited separable DFT of spec §2.3.2 option (b). The
// hard mask passes only bins near the (±½, ±½) corners, i.e. a contiguous row range Ky and column
// range Kx (41 of 160 for cutoff 0.5), so with E_n[k,t] = exp(−2πi·k·t/n):
//   A  = E_H[Ky,:] · x · E_W[Kx,:]ᵀ                         [|Ky|, |Kx|] complex
//   HF = Re( E_H[Ky,:]ᴴ · (M[Ky,Kx] ⊙ A) · conj(E_W[Kx,:]) ) / (H·W)
// as dense real products on cos/sin tables built per size in prepare(). The soft mask passes every
// bin, so there the band is the whole spectrum (a plain separable DFT).
// hpf_ref is the slow 2-D DFT summed term by term in double, for tests.
#pragma once

#include <cstdint>

#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"

namespace jfd3 {

enum class HpfMode { kHard, kSoft };

struct HpfParams {
  HpfMode mode = HpfMode::kHard;
  float cutoff = 0.5f;        // frm.HPF.cutoff (the threshold is σ(cutoff))
  float temperature = 0.02f;  // soft mode only
};

// torch.fft.fftfreq(n)[k] in float32, bit for bit.
float fftfreq(int64_t n, int64_t k);
// r[ky, kx] = sqrt(fy² + fx²) in float32 into a preshaped [h, w] view.
void frequency_radius(int64_t h, int64_t w, TensorView r);
// The mask value of one radius (the σ(cutoff) threshold computed in float32 as torch does).
float hpf_mask_value(const HpfParams& p, float radius);

// The reference: the full 2-D DFT of each channel, term by term in double, masked, inverted.
// x, y: [C, h, w] (y preshaped).
void hpf_ref(ConstTensorView x, const HpfParams& p, TensorView y);

class HighPassFilter {
 public:
  HighPassFilter() = default;
  explicit HighPassFilter(HpfParams params) : p_(params) {}

  // Builds the band, the mask inside it and the DFT tables for [channels, h, w] inputs.
  void prepare(int64_t channels, int64_t h, int64_t w);
  // x, y: [channels, h, w] as prepared (y preshaped; may not alias x). No allocation.
  void forward(ConstTensorView x, TensorView y, ThreadPool& pool) const;

  const HpfParams& params() const { return p_; }
  // The passing band: rows [ky0, ky1), columns [kx0, kx1) (empty when nothing passes).
  int64_t ky0() const { return ky0_; }
  int64_t ky1() const { return ky1_; }
  int64_t kx0() const { return kx0_; }
  int64_t kx1() const { return kx1_; }
  // Number of bins with a non-zero mask.
  int64_t passing() const { return passing_; }

 private:
  HpfParams p_;
  int64_t c_ = 0, h_ = 0, w_ = 0;
  int64_t ky0_ = 0, ky1_ = 0, kx0_ = 0, kx1_ = 0, passing_ = 0;
  // Tables of the band (ny = ky1 − ky0, nx = kx1 − kx0); phases reduced mod n in integers and
  // evaluated in double, so every float entry is correctly rounded.
  Tensor ch_, sh_;    // cos / sin(2π·ky·t/H) [ny, H]
  Tensor cw_, sw_;    // cos / sin(2π·kx·s/W) [nx, W]
  Tensor cwi_, swi_;  // the same divided by H·W (the inverse carries the whole scale) [nx, W]
  Tensor mask_;       // M[Ky, Kx] [ny, nx]
  // Per-channel scratch of the forward, each complex value kept as (re, −im): P = E_H[Ky]·x
  // [C, ny, W], A and then M ⊙ A [C, ny, nx],
  // Q = E_H[Ky]ᴴ·(M ⊙ A) [C, H, nx].
  mutable Tensor pr_, pi_, ar_, ai_, qr_, qi_;
};

}  // namespace jfd3
