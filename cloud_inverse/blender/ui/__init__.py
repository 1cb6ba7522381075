"""What the artist sees and clicks: saved properties (``props``), preferences, this
session's data and running job (``session``), the background jobs (``jobs``), operators,
the side panel and candidate thumbnails (``previews``). The scene-writing code they call
lives one level up (``blender``)."""
