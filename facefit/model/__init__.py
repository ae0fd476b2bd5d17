"""The anthropometric shape model (paper section 5): region PCA of registered fits, the 38 Farkas
landmarks' measurements, the RBF map from measurements to eigenmesh coefficients, synthesis and the
blend of Eq. 13. Heavy modules are imported where used."""
