"""The BGF system (place recognition from global features of scan-context images with a
dictionary): scan-context images -> global CNN features -> random projection -> k-means
reclassification into ``K`` classes -> a CNN classifier of those classes -> retrieval through
a dictionary from class to places, ranked by repetition.

How it fits the recognizer protocol (``docs/learned.md``):

* ``prepare``: the scan-context image (``rings x sectors`` maximum height per polar bin,
  ``descriptors.scan_context``; the paper's 40 x 120).
* ``describe``: ``[top classes (T), their probabilities (T), projected global feature (P),
  scan-context image (rings * sectors)]`` as one float32 vector. The classes are the
  classifier's ``lookup_classes`` (``T``) most probable ones: the dictionary *words* of the
  place (the default ``T = 1`` is the paper's top-1 look-up).
* The dictionary: a place is entered under each of its ``T`` classes, a query looks up each
  of its ``T`` classes, and a place's *repetition* is how many of the query's look-ups return
  it (``PlaceDictionary``). Places are ranked by repetition, most first; equal repetitions
  by the distance of the projected global features (the space the classes were drawn in).
* ``retrieval_key``: the ``K``-dim indicator of the place's classes beside ``0.5 x`` its unit
  projected feature. Squared L2 of two keys is ``2 (T - repetition) + |df|^2 / 4`` with
  ``|df|^2 / 4 <= 1 < 2``, so faiss's nearest keys *are* the dictionary's ranking.
* ``compare``: ``(T - repetition + |df| / 2) / (T + 1)`` in [0, 1) (the same order), and the
  yaw from the best column shift of the two scan-context images (Scan Context's rule,
  ``descriptors.polar.best_shift``).

The paper extracts the features with ImageNet VGG19 (fc7, 4096-d) and fine-tunes an ImageNet
VGG16 as the classifier; no pretrained weights can be had here, so the feature CNN is trained
on the training places with the triplet rule by reference distance (``train_triplets``) and
the classifier starts from the trained feature CNN (our transfer learning). Both CNNs pad the
sector axis circularly and pool globally, so they are invariant to column shifts of the image
by multiples of ``SECTOR_STRIDE`` (a yaw of 12 deg at 120 sectors, 180 deg included), and
random-yaw augmentation teaches the rest. The random projection and the k-means centres are
buffers of the network: they travel in the weights file.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import replace
from typing import Any, ClassVar

import numpy as np

from descriptors.learned.base import LearnedRecognizer, one_torch_thread
from descriptors.learned.training import (
    TrainingProgress,
    TrainingResult,
    TrainingSet,
    TrainingSettings,
    pair_table,
    seed_everything,
    train_triplets,
)
from descriptors.polar import best_shift
from slam.types import Place

# Sector down-sampling of the CNNs: column shifts by multiples of this leave features unchanged.
SECTOR_STRIDE = 4
# Weight of the feature part of the retrieval key: |0.5 df|^2 <= 1 < 2 = one repetition.
FEATURE_KEY_WEIGHT = 0.5


def _network_classes():
    """The torch modules (defined on first use so that importing this module stays light)."""
    import torch
    from torch import nn
    from torch.nn import functional as F

    class CircularConv(nn.Module):
        """3x3 convolution, circular along the sectors (azimuth wraps), zero-padded in range."""

        def __init__(self, inputs: int, outputs: int) -> None:
            super().__init__()
            self.conv = nn.Conv2d(inputs, outputs, 3, padding=(1, 0))
            self.norm = nn.GroupNorm(max(1, outputs // 8), outputs)

        def forward(self, x):
            return F.relu(self.norm(self.conv(F.pad(x, (1, 1, 0, 0), mode="circular"))))

    class Backbone(nn.Module):
        """A VGG-like stack on the ``(B, rings, sectors)`` image -> ``(B, 2 C)`` (global mean
        and max pooling). Pools: (2, 2), (2, 2), (2, 1): sectors down-sampled by 4 in all."""

        def __init__(self, channels: list[int], height_scale: float) -> None:
            super().__init__()
            self.height_scale = height_scale
            layers: list[nn.Module] = []
            previous = 1
            pools = [(2, 2), (2, 2), (2, 1)]
            for stage, width in enumerate(channels):
                layers += [CircularConv(previous, width), CircularConv(width, width)]
                if stage < len(pools):
                    layers.append(nn.MaxPool2d(pools[stage], ceil_mode=True))
                previous = width
            self.layers = nn.Sequential(*layers)
            self.output_dim = 2 * previous

        def forward(self, image):
            x = self.layers(image.unsqueeze(1) / self.height_scale)
            return torch.cat([x.mean(dim=(2, 3)), x.amax(dim=(2, 3))], dim=1)

    class FeatureNet(nn.Module):
        """Global feature of the image (the paper's VGG19 fc7): unit length."""

        def __init__(self, channels: list[int], height_scale: float, dim: int) -> None:
            super().__init__()
            self.backbone = Backbone(channels, height_scale)
            self.head = nn.Linear(self.backbone.output_dim, dim)

        def forward(self, image):
            return F.normalize(self.head(self.backbone(image)), dim=1)

    class Classifier(nn.Module):
        """The paper's Table 1: CNN -> FC(256) + ReLU -> dropout -> FC(K) (softmax outside)."""

        def __init__(self, channels: list[int], height_scale: float, hidden: int, classes: int,
                     dropout: float) -> None:
            super().__init__()
            self.backbone = Backbone(channels, height_scale)
            self.head = nn.Sequential(nn.Linear(self.backbone.output_dim, hidden), nn.ReLU(),
                                      nn.Dropout(dropout), nn.Linear(hidden, classes))

        def forward(self, image):
            return self.head(self.backbone(image))

    class RandomYaw(nn.Module):
        """Rolls each training image by a random number of sectors (a random yaw); passes
        images through unchanged in eval mode."""

        def __init__(self, inner: nn.Module) -> None:
            super().__init__()
            self.inner = inner

        def forward(self, image):
            if self.training:
                shifts = torch.randint(0, image.shape[-1], (len(image),))
                image = torch.stack([torch.roll(one, int(s), dims=-1) for one, s in zip(image, shifts)])
            return self.inner(image)

    class SCIDictionaryNet(nn.Module):
        """``(B, rings, sectors)`` images -> ``(B, K + P)``: class probabilities, then the unit
        projected global feature. ``projection`` (F x P) and ``centres`` (K x P) are buffers."""

        def __init__(self, hyper: dict[str, Any]) -> None:
            super().__init__()
            channels = [int(c) for c in hyper["channels"]]
            classes = max(1, int(hyper["classes"]))  # 0 (from the data) until training sets it
            self.features = FeatureNet(channels, float(hyper["height_scale"]), int(hyper["feature_dim"]))
            self.classifier = Classifier(channels, float(hyper["height_scale"]), int(hyper["classifier_hidden"]),
                                         classes, float(hyper["dropout"]))
            # Random projection as the paper's (Gaussian, variance 1/P): drawn from the seed given
            # to `untrained`, then fixed; it is a buffer, so the weights file carries it.
            projected = int(hyper["projected_dim"])
            self.register_buffer("projection", torch.randn(int(hyper["feature_dim"]), projected) / math.sqrt(projected))
            self.register_buffer("centres", torch.zeros(classes, projected))

        def project(self, features):
            return F.normalize(features @ self.projection, dim=1)

        def forward(self, image):
            probabilities = F.softmax(self.classifier(image), dim=1)
            return torch.cat([probabilities, self.project(self.features(image))], dim=1)

    return SCIDictionaryNet, RandomYaw


class PlaceDictionary:
    """The paper's retrieval dataset: an inverted index from class to the places entered under
    it. ``lookup`` returns places by repetition (how many of the query's classes list them),
    most first, equal repetitions by feature distance. What faiss on ``retrieval_key`` plus
    ``compare`` compute; kept explicit for tests and for reading."""

    def __init__(self) -> None:
        self.places: dict[int, list[int]] = {}
        self.features: dict[int, np.ndarray] = {}

    def add(self, place_id: int, classes: np.ndarray, feature: np.ndarray) -> None:
        for word in classes:
            self.places.setdefault(int(word), []).append(place_id)
        self.features[place_id] = np.asarray(feature, dtype=np.float64)

    def lookup(self, classes: np.ndarray, feature: np.ndarray) -> list[tuple[int, int]]:
        """(place id, repetition) of every place sharing a class with the query, ranked."""
        repetition = Counter(place for word in classes for place in self.places.get(int(word), []))
        feature = np.asarray(feature, dtype=np.float64)
        return sorted(repetition.items(),
                      key=lambda item: (-item[1], float(np.linalg.norm(self.features[item[0]] - feature))))


class SCIDictionary(LearnedRecognizer):
    name: ClassVar[str] = "sci-dictionary"
    defaults: ClassVar[dict[str, Any]] = {
        # the scan-context image (the paper: 40 x 120, L_max = 80 m; ours: Scan Context's 40 m)
        "rings": 40,
        "sectors": 120,
        "max_radius": 40.0,
        "height_offset": 2.0,
        "height_scale": 8.0,  # image / height_scale is the network input (heights of ~0-8 m)
        # both CNNs
        "channels": [16, 32, 64, 128],
        "feature_dim": 512,  # paper: 4096 (VGG19 fc7)
        "projected_dim": 128,  # paper: 256
        # k-means reclassification: classes = 0 takes len(places) / places_per_class
        "classes": 0,  # paper: 2000
        "places_per_class": 8,
        "kmeans_iterations": 25,
        # the classifier (the paper's Table 1 head) and its training (the paper: SGD, momentum 0.9,
        # batch 8, learning rate 1e-4 for an ImageNet-pretrained VGG16)
        "classifier_hidden": 256,
        "dropout": 0.5,
        "classifier_epochs": 8,
        # most steps a training takes per stage (a pass over 331 places: 41 / 42 steps an epoch)
        "feature_step_budget": 600,
        "classifier_step_budget": 1000,
        "classifier_batch_size": 8,
        "classifier_optimizer": "adam",  # or "sgd" (momentum 0.9, the paper's)
        "classifier_learning_rate": 1e-3,
        # dictionary words per place (the paper's top-1 class; 3 ranks by repetition 0-3)
        "lookup_classes": 1,
    }
    # The feature CNN's triplet stage (TrainingSettings; `map train --epochs` sets its epochs).
    training_defaults: ClassVar[dict[str, Any]] = {"epochs": 6, "batch_size": 8, "margin": 0.5,
                                                    "learning_rate": 1e-3}

    # -- the network and its input ---------------------------------------------------------
    def build_network(self):
        network_class, _ = _network_classes()
        hyper = self.hyper
        if int(hyper["rings"]) % 8 or int(hyper["sectors"]) % SECTOR_STRIDE:
            raise ValueError(f"{self.name}: rings must be a multiple of 8 and sectors of {SECTOR_STRIDE}")
        if not 1 <= int(hyper["lookup_classes"]):
            raise ValueError(f"{self.name}: lookup_classes must be at least 1")
        if int(hyper["classes"]) == 1 or int(hyper["classes"]) < 0:
            raise ValueError(f"{self.name}: classes must be 0 (from the places) or at least 2")
        if hyper["classifier_optimizer"] not in ("adam", "sgd"):
            raise ValueError(f"{self.name}: classifier_optimizer must be adam or sgd")
        return network_class(hyper)

    def prepare(self, place: Place) -> np.ndarray:
        return self._image_maker().describe(place).astype(np.float32)

    def _image_maker(self):
        from descriptors.scan_context import ScanContext

        if not hasattr(self, "_scan_context"):
            h = self.hyper
            # Unlevelled, as the models so far were trained (levelling is not a hyperparameter yet).
            self._scan_context = ScanContext(rings=int(h["rings"]), sectors=int(h["sectors"]),
                                             max_radius=float(h["max_radius"]), height_offset=float(h["height_offset"]),
                                             level=False)
        return self._scan_context

    @property
    def classes(self) -> int:
        return int(self.network.centres.shape[0])

    @property
    def lookups(self) -> int:
        return min(int(self.hyper["lookup_classes"]), self.classes)

    # -- descriptors -----------------------------------------------------------------------
    def describe_images(self, images: np.ndarray) -> np.ndarray:
        """``(B, rings, sectors)`` scan-context images -> ``(B, 2 T + P + rings * sectors)``."""
        out = self.embed(images)
        probabilities, features = out[:, : self.classes], out[:, self.classes:]
        top = np.argsort(-probabilities, axis=1, kind="stable")[:, : self.lookups]
        top_probabilities = np.take_along_axis(probabilities, top, axis=1)
        return np.concatenate([top.astype(np.float32), top_probabilities, features,
                               np.asarray(images, np.float32).reshape(len(images), -1)], axis=1)

    def describe(self, place: Place) -> np.ndarray:
        # One image at a time, as `map build` asks: on one thread (as slam.retrieval runs
        # faiss), since torch's thread start-up costs more than the work, and far more on a
        # busy machine.
        with one_torch_thread():
            return self.describe_images(self.prepare(place)[None])[0]

    def split(self, descriptor: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(classes (T,) int, their probabilities (T,), feature (P,), image (rings, sectors))."""
        t, p = self.lookups, int(self.hyper["projected_dim"])
        d = np.asarray(descriptor, dtype=np.float32).ravel()
        image = d[2 * t + p:].reshape(int(self.hyper["rings"]), int(self.hyper["sectors"]))
        return d[:t].astype(np.int64), d[t: 2 * t], d[2 * t: 2 * t + p], image

    def retrieval_key(self, descriptor: np.ndarray) -> np.ndarray:
        classes, _, feature, _ = self.split(descriptor)
        key = np.zeros(self.classes + len(feature), dtype=np.float32)
        key[classes] = 1.0
        key[self.classes:] = FEATURE_KEY_WEIGHT * feature
        return key

    def repetition(self, query: np.ndarray, candidate: np.ndarray) -> int:
        """How many of the query's dictionary look-ups return the candidate."""
        return len(set(self.split(query)[0].tolist()) & set(self.split(candidate)[0].tolist()))

    def compare(self, query: np.ndarray, candidate: np.ndarray) -> tuple[float, float | None]:
        q_classes, _, q_feature, q_image = self.split(query)
        c_classes, _, c_feature, c_image = self.split(candidate)
        shared = len(set(q_classes.tolist()) & set(c_classes.tolist()))
        feature_distance = 0.5 * float(np.linalg.norm(q_feature.astype(np.float64) - c_feature))
        _, yaw = best_shift(q_image, c_image)
        t = self.lookups
        return (t - shared + min(feature_distance, 1.0 - 1e-9)) / (t + 1), yaw

    # -- training --------------------------------------------------------------------------
    def fit_network(self, data: TrainingSet, settings: TrainingSettings,
                    progress: TrainingProgress | None = None) -> TrainingResult:
        import torch

        _, random_yaw = _network_classes()
        hyper = self.hyper
        rng = seed_everything(settings.seed)
        net = self.network
        classes = int(hyper["classes"]) or max(2, min(2000, len(data) // int(hyper["places_per_class"])))
        if classes > len(data):
            raise ValueError(f"{classes} classes need at least as many training places (got {len(data)})")
        if classes != net.centres.shape[0]:
            self.hyper = {**hyper, "classes": classes}
            net.classifier.head[-1] = torch.nn.Linear(int(hyper["classifier_hidden"]), classes)
            net.centres = torch.zeros(classes, int(hyper["projected_dim"]))
        hyper = self.hyper

        anchors = len(pair_table(data, settings).anchors)
        # An epoch is one pass over the anchors / places, up to the step budgets: a few thousand
        # places then train in the same time as ~750 (each epoch a fresh random share of them).
        # A steps_per_epoch the user gives holds for both stages.
        batch = int(hyper["classifier_batch_size"])
        epochs = int(hyper["classifier_epochs"])
        classifier_batches = min(math.ceil(len(data) / batch), max(1, int(hyper["classifier_step_budget"]) // epochs))
        if settings.steps_per_epoch is None:
            one_pass = max(1, math.ceil(anchors / settings.batch_size))
            budget = max(1, int(hyper["feature_step_budget"]) // settings.epochs)
            settings = replace(settings, steps_per_epoch=min(one_pass, budget))
        else:
            classifier_batches = min(classifier_batches, settings.steps_per_epoch)
        triplet_steps = settings.epochs * settings.steps_per_epoch
        classifier_steps = epochs * classifier_batches
        total = triplet_steps + classifier_steps

        def report(done: int, _stage_total: int, loss: float) -> None:  # one bar over both stages
            if progress is not None:
                progress(done, total, loss)

        start, start_cpu = time.perf_counter(), time.process_time()
        # 1. the global feature CNN, trained on our places (the paper's ImageNet VGG19 is not at hand)
        features = train_triplets(random_yaw(net.features), data, settings, progress=report, rng=rng)
        # 2. random projection + k-means reclassification (faiss)
        projected = self._projected_features(data.inputs)
        labels = self._reclassify(projected, classes, settings.seed)
        # 3. the classifier of the k-means classes, starting from the feature CNN's layers
        net.classifier.backbone.load_state_dict(net.features.backbone.state_dict())
        classifier_losses, accuracy = self._train_classifier(data.inputs, labels, settings, rng, random_yaw,
                                                             classifier_batches,
                                                             lambda done, loss: report(triplet_steps + done, 0, loss))
        net.eval()
        sizes = np.bincount(labels, minlength=classes)
        return TrainingResult(
            epoch_losses=features.epoch_losses, seconds=time.perf_counter() - start,
            cpu_seconds=time.process_time() - start_cpu, anchors=features.anchors,
            steps=features.steps + classifier_steps,
            extra={"feature_epoch_losses": [round(v, 6) for v in features.epoch_losses],
                   "classifier_epoch_losses": [round(v, 6) for v in classifier_losses],
                   "feature_steps_per_epoch": settings.steps_per_epoch, "classifier_steps_per_epoch": classifier_batches,
                   "classes": classes, "class_sizes": {"min": int(sizes.min()), "median": float(np.median(sizes)),
                                                       "max": int(sizes.max())},
                   "training_accuracy": round(accuracy, 4)},
        )

    def _projected_features(self, images: np.ndarray) -> np.ndarray:
        import torch

        net = self.network
        net.eval()
        out = []
        with torch.inference_mode():
            for start in range(0, len(images), 64):
                batch = torch.from_numpy(np.asarray(images[start: start + 64], dtype=np.float32))
                out.append(net.project(net.features(batch)).numpy())
        return np.concatenate(out)

    def _reclassify(self, projected: np.ndarray, classes: int, seed: int) -> np.ndarray:
        """k-means (faiss) of the projected features; stores the centres; returns the labels."""
        import faiss
        import torch

        samples = np.ascontiguousarray(projected, dtype=np.float32)
        kmeans = faiss.Kmeans(samples.shape[1], classes, niter=int(self.hyper["kmeans_iterations"]), seed=seed,
                              verbose=False, min_points_per_centroid=1)
        kmeans.train(samples)
        self.network.centres.copy_(torch.from_numpy(kmeans.centroids.copy()))
        _, labels = kmeans.index.search(samples, 1)
        return labels[:, 0].astype(np.int64)

    def _train_classifier(self, images: np.ndarray, labels: np.ndarray, settings: TrainingSettings,
                          rng: np.random.Generator, random_yaw, batches: int,
                          progress) -> tuple[list[float], float]:
        import torch
        from torch.nn import functional as F

        hyper = self.hyper
        model = random_yaw(self.network.classifier)
        # Transfer learning: the copied feature layers move at a tenth of the new head's rate
        # (at the head's rate, its first noisy gradients wipe out what the triplet stage learned).
        rate = float(hyper["classifier_learning_rate"])
        groups = [{"params": self.network.classifier.backbone.parameters(), "lr": rate / 10},
                  {"params": self.network.classifier.head.parameters(), "lr": rate}]
        if hyper["classifier_optimizer"] == "sgd":
            optimizer = torch.optim.SGD(groups, lr=rate, momentum=0.9, weight_decay=settings.weight_decay)
        else:
            optimizer = torch.optim.Adam(groups, lr=rate, weight_decay=settings.weight_decay)
        batch = int(hyper["classifier_batch_size"])
        inputs = torch.from_numpy(np.asarray(images, dtype=np.float32))
        targets = torch.from_numpy(labels)
        losses, done = [], 0
        for _epoch in range(int(hyper["classifier_epochs"])):
            model.train()
            order = rng.permutation(len(images))
            epoch = []
            for start in range(0, batches * batch, batch):
                chosen = torch.from_numpy(order[start: start + batch])
                loss = F.cross_entropy(model(inputs[chosen]), targets[chosen])
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                epoch.append(float(loss.detach()))
                done += 1
                progress(done, float(np.mean(epoch)))
            losses.append(float(np.mean(epoch)))
        model.eval()
        with torch.inference_mode():
            predicted = torch.cat([model(inputs[s: s + 64]).argmax(dim=1) for s in range(0, len(inputs), 64)])
        return losses, float((predicted == targets).float().mean())
