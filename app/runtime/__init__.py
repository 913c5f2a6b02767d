"""The process tree of ``preflab serve``: the supervisor, the learner process and its SQL-backed teacher."""
