"""Configuration of the neural submaps (plain dataclasses: the graph node reads it without importing torch)."""

from __future__ import annotations

from dataclasses import dataclass

from msn_backend.configfields import doc, section


@dataclass(frozen=True)
class FieldConfig:
    resolution: int = doc(128, "Plane size N of the tri-plane (three N x N planes).")
    channels: int = doc(16, "Feature channels C per plane.")
    hidden: int = doc(32, "Width of the decoder MLP's hidden layers.")
    layers: int = doc(2, "Hidden layers of the decoder MLP.")
    frequencies: int = doc(4, "Positional-encoding octaves of the contracted point.")
    inner_fraction: float = doc(
        0.8, "Share of each plane's width that the submap's bounds get; contraction maps the rest of space to the rim."
    )
    background_height: int = doc(
        256, "Rows of the submap's background colour map over ray directions (what rays that hit nothing see); 0: none."
    )


@dataclass(frozen=True)
class MapperConfig:
    field: FieldConfig = section(FieldConfig, "Tri-plane field and decoder of every submap.")
    device: str = doc("cpu", "Torch device the mapping node trains and renders on: cpu, cuda, cuda:N or auto.")
    # Allocation (paper: progressive multi-submap representation)
    delta_dist: float = doc(2.0, "Camera distance (m) from the active submap's centre that opens a new submap.")
    delta_vis: float = doc(0.6, "Visible share of the active submap's keyframes below which a new one opens.")
    anchor_sigma: float = doc(1e-3, "Sigma (rad and m) of the tight factor tying a submap anchor to its keyframe.")
    half_extent_m: float = doc(2.0, "Half size of a submap's bounds, centred this far in front of its anchor camera.")
    # Training and rendering
    image_width: int = doc(
        320, "The mapping node resamples keyframes wider than this for training (0 keeps what was sent)."
    )
    rays: int = doc(1024, "Rays per training step.")
    catch_up_share: float = doc(
        0.25, "Share of each step's rays for keyframes behind their fair share so far (late arrivals); rest uniform."
    )
    samples: int = doc(32, "Samples per training ray (and per ray of the fine rendering pass).")
    render_samples: int = doc(32, "Samples of the coarse rendering pass that finds the surface.")
    depth_band: float = doc(0.1, "Half of the samples fall within this relative band around the measured depth.")
    near_m: float = doc(0.1, "Nearest sample distance along a ray (m).")
    far_m: float = doc(
        4.0, "Farthest stratified sample (m); indoor default, on the living room 8 m cost 5 dB at equal budget."
    )
    lr: float = doc(3e-3, "Adam learning rate of the planes (1e-2 was 0.2 dB worse on the living room).")
    mlp_lr: float = doc(1e-2, "Adam learning rate of the decoder MLP and the background map.")
    depth_weight: float = doc(
        0.1, "Weight of the metric depth L1 against the photometric L2 (1.0 starved the colour: 0.5 dB less)."
    )
    free_space_weight: float = doc(1.0, "Weight of the loss that empties space in front of the measured surface.")
    empty_without_depth: bool = doc(
        False, "Pixels without sensor depth count as beyond range: their rays are emptied onto the background."
    )
    # Memory
    max_resident_mb: float = doc(
        128.0, "Frozen submaps' fields kept in memory; beyond it the least recently used go to disk."
    )
    # Inter-submap online distillation
    distill: bool = doc(True, "The previous submap teaches the active one on points in their overlap.")
    distill_points: int = doc(1024, "Overlap points per distillation step from the student's own training samples.")
    distill_surface_points: int = doc(
        1024, "More per step near the surfaces the teacher's keyframes measured, where the student's rays may not go."
    )
    w_g: float = doc(1.0, "Distillation weight on occupancy agreement (paper: omega_g).")
    w_c: float = doc(1.0, "Distillation weight on colour agreement (paper: omega_c).")
