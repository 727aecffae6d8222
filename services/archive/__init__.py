"""The archive service: holds the BC archive, answers novelty queries, records promotions."""
