"""The Faces scenario: the paper's synthetic face stream, as a package with one module per job.

- :mod:`.config`: :class:`FacesConfig` (the scenario's options and their defaults),
  :class:`FaceDataConfig` (the calibrated data and robot parameters) and the default split sizes;
- :mod:`.seeding`: the independent random streams every draw comes from;
- :mod:`.embeddings`: the synthetic identities (:func:`generate_face_embeddings`, with its
  calibration), users' embeddings files (:func:`load_face_embeddings`) and writing them;
- :mod:`.models`: the robot's SVM (:class:`RobotModel`) and the ``svm-all`` cloud (:class:`CloudSVM`);
- :mod:`.streams`: which face each step shows (:func:`sample_face_streams`) and the trace banks
  built from it (:func:`generate_face_traces`);
- :mod:`.banks`: data and banks built once per process (:func:`build_face_data`,
  :func:`build_face_banks`) and the scenario's data source :func:`faces_bank`;
- :mod:`.scenario`: the registry entries :data:`FACES_V0` and :data:`FACES_STAGED_V0` (and
  :func:`make_faces`, to build one outside the registry).
"""

from __future__ import annotations

from offbench.envs.faces.banks import build_face_banks, build_face_data, faces_bank
from offbench.envs.faces.config import DEFAULT_SPLIT_SIZES, FaceDataConfig, FacesConfig
from offbench.envs.faces.embeddings import IMAGE_SPLITS, FaceEmbeddings, generate_face_embeddings, load_face_embeddings
from offbench.envs.faces.models import CLOUD_MODELS, CloudSVM, FaceModel, RobotModel
from offbench.envs.faces.scenario import FACES_OPTIONS, FACES_STAGED_V0, FACES_V0, make_faces
from offbench.envs.faces.streams import FaceStreams, generate_face_traces, sample_face_streams

__all__ = [
    "make_faces",
    "FACES_V0",
    "FACES_STAGED_V0",
    "FACES_OPTIONS",
    "FacesConfig",
    "DEFAULT_SPLIT_SIZES",
    "FaceDataConfig",
    "FaceEmbeddings",
    "FaceStreams",
    "FaceModel",
    "RobotModel",
    "CloudSVM",
    "CLOUD_MODELS",
    "IMAGE_SPLITS",
    "generate_face_embeddings",
    "load_face_embeddings",
    "sample_face_streams",
    "generate_face_traces",
    "build_face_data",
    "build_face_banks",
    "faces_bank",
]
