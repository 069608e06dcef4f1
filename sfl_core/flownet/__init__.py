"""A small scene flow network trained on sfl's labels, on a CPU.

    model.py     SceneFlowNet (FLOT-style candidate matching + a differentiable rigid stage), FlowNetConfig
    coarse.py    the rigid stage's starting guess: bird's-eye-view correlation (no learning)
    graph.py     kNN indices (scipy cKDTree, no gradients) and gathers
    layers.py    EdgeConv, the graph convolution
    matching.py  soft correspondence over candidate sets
    rigid.py     weighted rigid fit (Horn's quaternion method)
    losses.py    supervised end-point and self-supervised Chamfer + smoothness losses
    data.py      training items from labels (exports, fits) and from real pairs
    config.py    TrainConfig and its presets (no torch)
    train.py     the training loop, validation, checkpoints, resume
    infer.py     a trained network on a whole scan pair (every row gets a flow)
    validate.py  the benchmark's metrics per pair and pooled
    run.py       the run folder's files (config.json, metrics.jsonl/.csv, last.pt, best.pt, plot.png, run.json)

Importing this package imports torch (the training config alone: ``sfl_core.flownet.config``).
"""

from .config import TRAIN_PRESETS as TRAIN_PRESETS
from .config import TrainConfig as TrainConfig
from .config import resolve_train_config as resolve_train_config
from .data import LabelSamples as LabelSamples
from .data import PairSamples as PairSamples
from .data import TrainingSet as TrainingSet
from .data import label_source as label_source
from .infer import Prediction as Prediction
from .infer import predict_flow as predict_flow
from .model import FLOWNET_PRESETS as FLOWNET_PRESETS
from .model import FlowNetConfig as FlowNetConfig
from .model import SceneFlowNet as SceneFlowNet
from .train import ValidationSet as ValidationSet
from .train import load_model as load_model
from .train import train as train
from .validate import pair_metrics as pair_metrics
from .validate import pool_metrics as pool_metrics

__all__ = [
    "FLOWNET_PRESETS", "FlowNetConfig", "LabelSamples", "PairSamples", "Prediction", "SceneFlowNet", "TRAIN_PRESETS",
    "TrainConfig", "TrainingSet", "ValidationSet", "label_source", "load_model", "pair_metrics", "pool_metrics",
    "predict_flow", "resolve_train_config", "train",
]
