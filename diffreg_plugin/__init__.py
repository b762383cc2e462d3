"""diffreg_plugin: Diff-Reg denoising heads for existing coarse matchers."""
