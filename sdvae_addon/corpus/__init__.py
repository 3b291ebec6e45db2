"""The synthetic facial-detail corpus (known identity, expression, age), its preprocessing, storage and FaceScape."""
