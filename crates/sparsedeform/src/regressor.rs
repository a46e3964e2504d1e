//! The interface shared by the regressors (kernel CCA, RBF, ridge): fixed input and output
//! dimensions and an allocation-free prediction.

/// A fitted map from `input_dim` inputs to `output_dim` outputs.
pub trait Regressor {
    /// Input dimension `dx`.
    fn input_dim(&self) -> usize;

    /// Output dimension `dy`.
    fn output_dim(&self) -> usize;

    /// Prediction at `x` (`dx`) written to `out` (`dy`); does not allocate.
    ///
    /// Panics when `x` or `out` has the wrong length (a caller bug).
    fn predict_into(&self, x: &[f64], out: &mut [f64]);

    /// Prediction at `x` (`dx`), a new `dy` vector.
    #[track_caller]
    fn predict(&self, x: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; self.output_dim()];
        self.predict_into(x, &mut out);
        out
    }
}
