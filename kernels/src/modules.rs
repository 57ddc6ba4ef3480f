//! candle-nn's conv layers with the fast kernels underneath.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Conv2dConfig, ConvTranspose2dConfig, VarBuilder};

/// A dense layer; same parameters (`weight` `out × in`, `bias`) and initialisation as
/// [`candle_nn::linear`].
#[derive(Clone, Debug)]
pub struct Linear {
    inner: candle_nn::Linear,
}

impl Linear {
    /// Like [`candle_nn::linear`].
    pub fn new(inp: usize, out: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Linear {
            inner: candle_nn::linear(inp, out, vb)?,
        })
    }

    pub fn weight(&self) -> &Tensor {
        self.inner.weight()
    }

    pub fn bias(&self) -> Option<&Tensor> {
        self.inner.bias()
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        crate::linear(x, self.inner.weight(), self.inner.bias())
    }
}

/// A 2-D convolution layer; same parameters (`weight`, `bias`) and initialisation as
/// [`candle_nn::conv2d`].
#[derive(Clone, Debug)]
pub struct Conv2d {
    inner: candle_nn::Conv2d,
}

impl Conv2d {
    /// Like [`candle_nn::conv2d`].
    pub fn new(
        c_in: usize,
        c_out: usize,
        k: usize,
        cfg: Conv2dConfig,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Conv2d {
            inner: candle_nn::conv2d(c_in, c_out, k, cfg, vb)?,
        })
    }

    pub fn weight(&self) -> &Tensor {
        self.inner.weight()
    }

    pub fn bias(&self) -> Option<&Tensor> {
        self.inner.bias()
    }
}

impl From<candle_nn::Conv2d> for Conv2d {
    fn from(inner: candle_nn::Conv2d) -> Self {
        Conv2d { inner }
    }
}

impl Conv2d {
    /// `relu(self.forward(x))` as one op where the fast kernels run ([`crate::conv2d_relu`]).
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, true)
    }

    /// The fast kernels' conv2d (with the fused ReLU if `relu`), or candle-nn's layer (then
    /// [`crate::relu`]) for what they do not cover.
    fn apply(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        let cfg = self.inner.config();
        if !crate::conv::handled(x) || cfg.dilation != 1 || cfg.groups != 1 {
            let y = self.inner.forward(x)?;
            return if relu { crate::relu(&y) } else { Ok(y) };
        }
        let conv = if relu {
            crate::conv2d_relu
        } else {
            crate::conv2d
        };
        conv(
            x,
            self.inner.weight(),
            self.inner.bias(),
            cfg.padding,
            cfg.stride,
        )
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, false)
    }
}

/// A 2-D transposed convolution layer; same parameters and initialisation as
/// [`candle_nn::conv_transpose2d`].
#[derive(Clone, Debug)]
pub struct ConvTranspose2d {
    inner: candle_nn::ConvTranspose2d,
}

impl ConvTranspose2d {
    /// Like [`candle_nn::conv_transpose2d`].
    pub fn new(
        c_in: usize,
        c_out: usize,
        k: usize,
        cfg: ConvTranspose2dConfig,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(ConvTranspose2d {
            inner: candle_nn::conv_transpose2d(c_in, c_out, k, cfg, vb)?,
        })
    }

    pub fn weight(&self) -> &Tensor {
        self.inner.weight()
    }

    pub fn bias(&self) -> Option<&Tensor> {
        self.inner.bias()
    }

    pub fn config(&self) -> &ConvTranspose2dConfig {
        self.inner.config()
    }
}

impl From<candle_nn::ConvTranspose2d> for ConvTranspose2d {
    fn from(inner: candle_nn::ConvTranspose2d) -> Self {
        ConvTranspose2d { inner }
    }
}

impl Module for ConvTranspose2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let cfg = self.inner.config();
        if !crate::conv::handled(x) || cfg.dilation != 1 {
            return self.inner.forward(x);
        }
        let w = self.inner.weight();
        crate::conv_transpose2d(
            x,
            w,
            self.inner.bias(),
            cfg.padding,
            cfg.output_padding,
            cfg.stride,
        )
    }
}
