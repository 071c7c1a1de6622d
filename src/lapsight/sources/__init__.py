"""Sources: where frames come from (video files and image folders, cameras, the TCP stream).
The synthetic box trainer that renders ground truth is :mod:`lapsight.synthetic`."""
