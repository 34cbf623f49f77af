"""The paper's experiments as commands: noise, rigid, stability and ablation sweeps."""
