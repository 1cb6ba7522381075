"""What the artist sees and clicks: properties, preferences, operators, the side panel and
candidate previews. The scene-writing code they call lives one level up (``blender``)."""
