"""The Faces scenarios: the paper's synthetic stream of faces, seen and unseen by the robot.

``Faces-v0`` plays it under the paper's protocol (one decision per step), ``Faces-Staged-v0`` under
the published code's staged protocol. The embeddings, the robot's SVM and the traces are generated
by offbench (:mod:`offbench.envs.faces.embeddings`, :mod:`~offbench.envs.faces.models`,
:mod:`~offbench.envs.faces.streams`); a user can bring their own embeddings file
(``embeddings=...``) or recorded traces (``traces=...``). Both entries are written the one way of
:mod:`offbench.envs.scenario`: their options are the fields of
:class:`~offbench.envs.faces.config.FacesConfig`, their data source is
:func:`~offbench.envs.faces.banks.faces_bank`.
"""

from __future__ import annotations

from typing import Any

from offbench.envs.faces.banks import faces_bank
from offbench.envs.faces.config import FACE_PAYLOAD_BYTES, FacesConfig
from offbench.envs.offload import OffloadEnv
from offbench.envs.scenario import make_scenario_env, scenario_entry
from offbench.options import Option

__all__ = ["make_faces", "FACES_V0", "FACES_STAGED_V0", "FACES_OPTIONS", "FACE_PAYLOAD_BYTES", "FacesConfig"]

#: The options of ``Faces-v0`` and ``Faces-Staged-v0``, derived from :class:`FacesConfig`.
FACES_OPTIONS: dict[str, Option] = FacesConfig.options()


def make_faces(
    *,
    num_envs: int = 1,
    seed: int = 0,
    split: str = "test",
    protocol: str = "paper",
    privileged: bool = False,
    env_id: str | None = None,
    **options: Any,
) -> OffloadEnv:
    """Build a Faces env outside the registry (``offbench.make_env("Faces-v0", ...)`` is the usual door).

    Args:
        num_envs: batch size.
        seed: seed of the env's reset generator.
        split: ``train``, ``val`` or ``test`` traces (disjoint seeds; test faces are disjoint images).
        protocol: ``paper`` or ``staged``.
        privileged: emit the whole episode under ``"privileged"`` (for the oracle only).
        env_id: registry id to record (default: the protocol's, ``Faces-v0`` or ``Faces-Staged-v0``).
        **options: the options of :class:`FacesConfig`, checked against their declarations.

    Returns:
        An :class:`OffloadEnv`.

    Raises:
        OptionError: for an unknown or invalid option (one line naming it).
    """
    env_id = env_id or ("Faces-Staged-v0" if protocol == "staged" else "Faces-v0")
    return make_scenario_env(
        FacesConfig.from_options(options, env_id), faces_bank, env_id=env_id, num_envs=num_envs, seed=seed,
        split=split, protocol=protocol, privileged=privileged,
    )


FACES_V0 = scenario_entry(
    "Faces-v0",
    "synthetic face stream (12 identities, 2 unseen), paper protocol: one decision per step",
    FacesConfig,
    faces_bank,
)
FACES_STAGED_V0 = scenario_entry(
    "Faces-Staged-v0",
    "synthetic face stream, the published code's staged protocol: queries do not end a step",
    FacesConfig,
    faces_bank,
    protocol="staged",
)
